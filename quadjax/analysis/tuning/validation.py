"""Validation of tuned gains on held-out flights, and the tail screen.

The validation set is fixed: seeds from a stream training never draws from
(:data:`~quadjax.analysis.sampling.VALIDATION_STREAM`), flown every ``val_every`` steps with the
sweep machinery (hard saturation, as a sweep runs), at the scenario's own length (60 s for
scenario 2; ``val_duration`` overrides it) even when training flies shorter flights: gains
can pass 10 s and diverge within 60 s.

The score (:func:`validation_score`, lower is better) is the mean position rms of the
healthy flights, plus 10 times the diverged fraction (one lost flight in 32 costs 0.31 m),
plus 10 per unit of mean-energy rise beyond 10 % of the starting gains'.

**The tail screen** (``tail_count > 0``). 64 flights cannot see a one-in-a-thousand loss.
A point whose score beats the best so far is also flown on ``tail_count`` more held-out
flights (a stream of their own, :data:`~quadjax.analysis.sampling.TAIL_STREAM`), and it is returned
only if none of them diverges. Zero failures in n flights bound the failure probability
below 3 / n at 95 % (the rule of three): 3,000 flights see a 1e-3 loss.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadjax.analysis.sampling import TAIL_STREAM, VALIDATION_STREAM, stream_seed
from quadjax.analysis.sweep import SweepResult, SweepSpec, run_sweep
from quadjax.loop.scenarios import Scenario, get_scenario

#: The tail screen's flights per scenario with ``--adversarial``: 0 of 3,000 bounds the
#: failure probability below 1e-3 (95 %).
TAIL_COUNT = 3000


def validation_score(result: SweepResult, energy_ref: float | None) -> float:
    """The score of one validation sweep (see the module docstring)."""
    ok = ~result.diverged
    score = float(result.position_rms[ok].mean()) if ok.any() else 1e3
    score += 10.0 * float((~ok).mean())
    if energy_ref and ok.any():
        score += 10.0 * max(0.0, float(result.column("energy_j")[ok].mean()) / energy_ref - 1.10)
    return score


class Validator(NamedTuple):
    """The held-out flights of a tuning run, one scenario each."""

    scenarios: tuple  # the scenarios at validation length
    seeds: tuple  # validation base seeds
    tail_seeds: tuple  # tail-screen base seeds
    count: int
    tail_count: int
    inertia_spread: float

    @classmethod
    def of(cls, scenarios, base_seed, count, tail_count, inertia_spread, duration=None):
        """Validation flies each scenario's own length, at least the training flights'."""
        scs = tuple(
            s.replace(config=s.config.replace(duration=duration or max(
                s.config.duration, get_scenario(s.number).config.duration)))
            for s in scenarios
        )  # fmt: skip
        seeds = tuple(stream_seed(base_seed, VALIDATION_STREAM + j) for j in range(len(scs)))
        tails = tuple(stream_seed(base_seed, TAIL_STREAM + j) for j in range(len(scs)))
        return cls(scs, seeds, tails, count, tail_count, inertia_spread)

    def _fly(self, gains, seeds, count, while_compiling=None) -> list:
        out = []
        for s, seed in zip(self.scenarios, seeds, strict=True):
            spec = SweepSpec(count, self.inertia_spread, base_seed=seed)
            out.append(run_sweep(_with_gains(s, gains), spec, chunk=min(count, 1024),
                                 while_compiling=while_compiling))  # fmt: skip
            while_compiling = None  # beside the first compilation only
        return out

    def sweeps(self, gains, while_compiling=None) -> list:
        """The validation sweeps of ``gains``, one per scenario; ``while_compiling``: a task
        run beside the first one's compilation (:func:`quadjax.analysis.sweep.run_sweep`)."""
        return self._fly(gains, self.seeds, self.count, while_compiling)

    def score(self, gains, energy_refs) -> float:
        return mean_score(self.sweeps(gains), energy_refs)

    def tail_losses(self, gains) -> int:
        """Diverged flights of ``gains`` among the ``tail_count`` tail-screen flights of
        every scenario."""
        return int(sum(r.diverged.sum() for r in self._fly(gains, self.tail_seeds,
                                                           self.tail_count)))  # fmt: skip


def mean_score(results, energy_refs) -> float:
    """The validation score of a set of sweeps (one per scenario): their scores' mean."""
    return float(np.mean([validation_score(r, e) for r, e in zip(results, energy_refs,
                                                                 strict=True)]))  # fmt: skip


def energy_refs(results) -> list:
    """Mean energies of the starting gains' validation sweeps (the score's reference)."""
    return [float(r.summary["metrics"]["energy_j"]["mean"]) if r.summary["metrics"]["energy_j"]
            else None for r in results]  # fmt: skip


def _with_gains(sc: Scenario, gains) -> Scenario:
    return sc.replace(params=sc.params._replace(gains=gains))
