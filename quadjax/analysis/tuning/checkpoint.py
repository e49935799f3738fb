"""Checkpoints of a tuning run: the method's state (its leaves), the history, the best point
and, in an adversarial run, the next step's starts, in one checksummed npz file
(:func:`quadjax._base.files.write_checked_npz`) owned by a fingerprint of the run's settings."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import files
from quadjax._base.validation import ValidationError

CHECKPOINT = "checkpoint.npz"


def fingerprint(spec, scenarios, names) -> str:
    """What a checkpoint must match to be resumed."""
    d = {"spec": repr(spec), "names": list(names),
         "scenarios": [(sc.number, repr(sc.config), repr(jax.tree_util.tree_map(
             lambda x: np.asarray(x).tolist(), sc.params)))
             for sc in scenarios]}  # fmt: skip
    return json.dumps(d, sort_keys=True)


def _owner(fp: str) -> str:
    return hashlib.sha256(fp.encode()).hexdigest()[:16]


def _keyed(tree, prefix: str) -> dict:
    """A pytree's leaves keyed by their paths (``state['mu']``, ``extra[0].gust``): a
    changed state's structure fails to load by name, not silently by position."""
    return {prefix + jax.tree_util.keystr(k): x
            for k, x in jax.tree_util.tree_flatten_with_path(tree)[0]}  # fmt: skip


def save(path: Path, state, meta: dict, extra=None):
    """Write ``state`` (a pytree), ``meta`` (JSON) and ``extra`` (a pytree or None)."""
    arrays = {k: np.asarray(x) for k, x in _keyed(state, "state").items()}
    if extra is not None:
        arrays.update({k: np.asarray(x) for k, x in _keyed(extra, "extra").items()})
    files.write_checked_npz(path, _owner(meta["fingerprint"]), meta=np.asarray(json.dumps(meta)),
                            **arrays)  # fmt: skip


def load(path: Path, state, fp: str, extra=None):
    """``(state, meta, extra)`` from ``path``, shaped like the templates ``state`` and
    ``extra``; a clean :class:`~quadjax._base.validation.ValidationError` for a missing, damaged
    or foreign checkpoint."""
    if not path.exists():
        raise ValidationError(f"resume: no checkpoint {path} (was the run started with this "
                              "out folder?)", "resume")  # fmt: skip
    try:
        z = files.read_checked_npz(path, _owner(fp))
    except files.DamagedFile as e:
        if e.reason.startswith("belongs to another spec"):
            raise ValidationError(
                f"resume: the checkpoint {path} belongs to another run (scenario, gains, method "
                "or settings differ); give the same command as the interrupted run",
                "resume",
            ) from None
        raise ValidationError(f"resume: the checkpoint {path} is damaged ({e.reason}); start "
                              "over: the same command without --resume, with --force",
                              "resume") from None  # fmt: skip
    meta = json.loads(str(z["meta"]))

    def restore(template, prefix):
        want = _keyed(template, prefix)
        have = {k for k in z if k.startswith(prefix)}
        if have != set(want):
            raise ValidationError(f"resume: the checkpoint {path} holds another method's state "
                                  f"({sorted(have ^ set(want))[:3]} differ); give the same "
                                  "command as the interrupted run", "resume")  # fmt: skip
        leaves = [jnp.asarray(z[k], np.asarray(o).dtype) for k, o in want.items()]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)

    return restore(state, "state"), meta, None if extra is None else restore(extra, "extra")
