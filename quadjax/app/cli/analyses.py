"""The analysis commands: worst-case, sensitivity and failure-prob."""

from __future__ import annotations

import dataclasses

import numpy as np

from quadjax._base.validation import ValidationError
from quadjax.analysis import (
    elasticities,
    falsification,
    reliability,
    sweep,
)
from quadjax.app import api, reports
from quadjax.app.cli.commands import _build, _hold
from quadjax.app.cli.parser import (
    FAILURE_FIELDS,
    SENSITIVITY_FIELDS,
    WORST_CASE_FIELDS,
    _spec_kwargs,
)


def _multiples(text: str) -> list:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = [-1.0]
    if not values or any(not (v >= 0) or v > 100 for v in values):
        raise ValidationError(f"random = {text!r}: expected multiples in [0, 100], "
                              "comma-separated (0: no random sweep)", "random")  # fmt: skip
    return [v for v in values if v > 0]


def cmd_worst_case(a) -> int:
    multiples = _multiples(a.random)
    spec = falsification.WorstCaseSpec(**_spec_kwargs(a, *WORST_CASE_FIELDS))
    sc = _build(a)
    out = _hold(a, f"runs/worst{a.scenario}", {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc),
                   "random": multiples})  # fmt: skip
    unit = falsification.MARGINS[a.margin].unit
    ball = (f"the ball ||u|| <= {spec.beta:g}" if spec.around == "origin" else
            f"||u - u_start|| <= {spec.radius:g} around the random batch's worst flights")  # fmt: skip
    print(f"quadjax worst-case: scenario {sc.number}, {sc.config.controller}, "
          f"{sc.config.duration:g} s flights, max {a.margin} inside the box (spread "
          f"{spec.inertia_spread:g}) and {ball}; the worst flight found, no probability "
          f"(quadjax failure-prob gives that), {spec.budget} flights -> {out}")  # fmt: skip
    found = api.worst_case(sc, spec, progress=True)
    baselines = []
    for m in multiples:
        b = falsification.random_worst(sc, spec, max(1, int(round(m * spec.budget))), spec.seed)
        baselines.append({**b, "multiple": m})
    flight = api.simulate(sc, disturbance=found.disturbance)  # recorded, for the figures
    reports.write_worst_case(
        out, found, spec, flight, baselines, command=" ".join(["quadjax", *a.argv])
    )
    print(f"  worst {a.margin}: {found.margin:.5g} {unit}{' (diverged)' if found.diverged else ''}"
          f" at ||u|| = {found.norm:.3g} (push {found.push:.3g}), factors "
          f"{np.round(np.asarray(found.disturbance.factors), 3).tolist()}; {found.flights} flights "
          f"in {found.wall_s:.1f} s (compile {found.compile_s:.1f} s)")  # fmt: skip
    for b in baselines:
        print(f"  random x{b['multiple']:g}: worst {b['worst']:.5g} {unit} of {b['flights']} "
              f"flights ({b['diverged']} diverged) in {b['wall_s']:.1f} s")  # fmt: skip
    print(f"  wrote {out}/worst.npz, worst.json, comparison.csv and figures; replay it with "
          f"quadjax simulate --replay {out}/worst.npz")  # fmt: skip
    return 0


def cmd_sensitivity(a) -> int:
    spec = elasticities.SensitivitySpec(**_spec_kwargs(a, *SENSITIVITY_FIELDS))
    sc = _build(a)
    fields = {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc)}
    out = _hold(a, f"runs/sensitivity{a.scenario}", fields)
    print(f"quadjax sensitivity: scenario {sc.number}, {sc.config.controller}, d log {a.metric} "
          f"/ d log parameter over {spec.count} flights of {sc.config.duration:g} s -> {out}")  # fmt: skip
    r = elasticities.sensitivity(sc, spec)
    reports.write_sensitivity(out, r, sc, command=" ".join(["quadjax", *a.argv]))
    print(f"  {r['used']} of {r['flights']} flights used (healthy, nonzero metric), "
          f"{r['wall_s']:.1f} s; the largest elasticities (mean, spread):")  # fmt: skip
    for row in r["rows"][:10]:
        print(f"  {row['parameter']:>22}: {row['mean']:+.3f} +- {row['std']:.3f}")
    print(f"  wrote {out}/sensitivity.csv, summary.json and tornado.png")
    return 0


def cmd_failure_prob(a) -> int:
    spec = reliability.FailureSpec(**_spec_kwargs(a, *FAILURE_FIELDS))
    if a.resume and a.out is None:
        raise ValidationError("resume needs out (the folder of the interrupted run)", "out")
    sc = _build(a)
    fields = {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc)}
    out = _hold(a, f"runs/failure{a.scenario}", fields, keep=(reliability.CHECKPOINT,))
    print(f"quadjax failure-prob: scenario {sc.number}, {sc.config.controller}, P({a.event}) by "
          f"{a.method} over {spec.flights} flights of {sc.config.duration:g} s -> {out}")  # fmt: skip
    r = reliability.failure_probability(sc, spec, progress=True, out=out, resume=a.resume)
    reports.write_failure_prob(out, r, sc, command=" ".join(["quadjax", *a.argv]))
    if r.get("reason"):
        print(f"  method {r['method']}: {r['reason']}")
    ci = ("no interval" if r["ci_high"] is None
          else f"95 % interval [{r['ci_low']:.3g}, {r['ci_high']:.3g}]")  # fmt: skip
    extra = f", beta {r['beta']:.3f}" if "beta" in r else ""
    extra += f", effective sample size {r['ess']:.0f}" if "ess" in r else ""
    if a.method in ("form", "is"):
        extra += " (the failure mode around the design point, not p: docs/robustness.md)"
    point = "no estimate" if r["p"] is None else f"p = {r['p']:.4g}"
    print(f"  {point}, {ci}; {r['flights']} flights{extra}, {r['wall_s']:.1f} s")
    also = ", worst.npz and worst.json" if r.get("worst") is not None else ""
    print(f"  wrote {out}/summary.json, estimate.png{also}")
    return 0
