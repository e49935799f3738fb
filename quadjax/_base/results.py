"""What every analysis result shares: a frozen record whose fields also read by key (the
summary's names: ``result["p"]`` is ``result.p``), and a table as pandas where one fits."""

from __future__ import annotations

import dataclasses


class Result:
    """A mixin for frozen dataclasses of results: ``r[name]`` and ``r.get(name, default)``
    read fields (the keys of the summary.json the result is written to)."""

    def __getitem__(self, name: str):
        if name not in self.keys():
            raise KeyError(name)
        return getattr(self, name)

    def get(self, name: str, default=None):
        return getattr(self, name, default) if name in self.keys() else default

    def __contains__(self, name: str) -> bool:
        return name in self.keys() and getattr(self, name) is not None

    def to_dict(self) -> dict:
        """The fields as a (shallow) dict."""
        return {k: getattr(self, k) for k in self.keys()}

    def keys(self) -> tuple:
        return tuple(f.name for f in dataclasses.fields(self))  # type: ignore[arg-type]


def pandas():
    """pandas, or an ImportError that names the extra that brings it."""
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("a result's to_pandas needs pandas: pip install 'quadjax[jupyter]' "
                          "(or pip install pandas)") from None  # fmt: skip
    return pd
