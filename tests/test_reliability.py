"""Failure probabilities: on an analytic toy (a linear limit state in standard-normal space,
p = Phi(-beta) in closed form) HL-RF finds the design point, importance sampling is
unbiased and its interval covers p at the nominal rate; Wilson's interval; events; the
command on the real loop at a small size."""

import json
import math

import numpy as np
import pytest

import quadjax
from quadjax.analysis import reliability as R
from quadjax.app.cli import main


def _phi_minus(beta):
    return 0.5 * math.erfc(beta / math.sqrt(2))


def test_hlrf_reaches_the_design_point_of_a_linear_limit_state_in_one_step():
    rng = np.random.default_rng(0)
    a = rng.normal(size=20)
    a /= np.linalg.norm(a)
    beta = 3.0
    z = np.zeros((20, 1))
    g = a @ z - beta  # g(z) = a.z - beta: failure where g >= 0
    z1 = np.asarray(R.hlrf_step(z, g, np.tile(a[:, None], (1, 1))))
    np.testing.assert_allclose(z1[:, 0], beta * a, atol=1e-6)
    # from anywhere: the linearised surface is the surface
    z0 = rng.normal(size=(20, 1))
    z1 = np.asarray(R.hlrf_step(z0, a @ z0 - beta, a[:, None]))
    np.testing.assert_allclose(z1[:, 0], beta * a, atol=1e-6)


@pytest.mark.parametrize("offset", [0.0, 0.7], ids=["at-design-point", "off-design-point"])
def test_importance_sampling_is_unbiased_and_its_interval_covers_p(offset):
    """400 repeated estimates of p = Phi(-3) with 400 samples each: the mean is p within
    three standard errors of the mean, at the design point and off it (IS is unbiased for
    any proposal). At the design point the 95 % interval covers p in 91 to 98 % of runs (a
    binomial 95 % band for 400 runs); off it the weights are heavy-tailed and the normal
    interval covers less at this n (measured 73 %, stated in the module docstring)."""
    rng = np.random.default_rng(1)
    dim, beta, n, runs = 20, 3.0, 400, 400
    a = np.zeros(dim)
    a[0] = 1.0
    p_true = _phi_minus(beta)
    shift = beta * a
    shift[1] = offset * beta  # a proposal off the design point: still unbiased, wider
    estimates, covered, widths = [], 0, []
    for _ in range(runs):
        z = rng.normal(size=(n, dim))
        x = z + shift
        failed = x @ a >= beta
        log_w = -(z @ shift) - 0.5 * shift @ shift
        est = R.is_estimate(failed, log_w)
        estimates.append(est["p"])
        covered += est["ci_low"] <= p_true <= est["ci_high"]
        widths.append(est["ci_high"] - est["ci_low"])
    estimates = np.asarray(estimates)
    sem = estimates.std(ddof=1) / math.sqrt(runs)
    assert abs(estimates.mean() - p_true) < 3 * sem, (estimates.mean(), p_true, sem)
    if offset == 0.0:
        assert 0.91 <= covered / runs <= 0.98, covered / runs
    else:
        assert covered / runs < 0.91  # the documented limit: a proposal off the design point
    # plain Monte Carlo with the same n sees nothing: its Wilson interval is far wider
    lo, hi = R.wilson(0, n)
    assert np.median(widths) < (0.1 if offset == 0.0 else 0.2) * (hi - lo)


def test_wilson_interval_matches_its_closed_form_and_covers():
    lo, hi = R.wilson(21, 1000)
    assert lo == pytest.approx(0.01378, abs=2e-5) and hi == pytest.approx(0.03189, abs=2e-5)
    assert R.wilson(0, 10)[0] == 0.0 and R.wilson(10, 10)[1] == pytest.approx(1.0)
    rng = np.random.default_rng(2)
    p, n = 0.02, 500
    cover = np.mean([(lambda c: c[0] <= p <= c[1])(R.wilson(int(k), n))
                     for k in rng.binomial(n, p, size=2000)])  # fmt: skip
    assert 0.93 <= cover <= 0.97


def test_no_failing_sample_gives_no_interval():
    est = R.is_estimate(np.zeros(10, bool), np.zeros(10))
    assert est["p"] == 0.0 and est["ci_high"] is None and est["failures"] == 0


def test_events_parse_and_name_the_field():
    assert R.parse_event("diverged") == ("diverged", None)
    assert R.parse_event("tilt:30") == ("tilt", 30.0)
    assert R.parse_event("error:0.5") == ("error", 0.5)
    for bad in ("flipped", "tilt:", "tilt:120", "error:-1", "tilt:x"):
        with pytest.raises(quadjax.ValidationError, match="event"):
            R.parse_event(bad)
    with pytest.raises(quadjax.ValidationError, match="method"):
        R.FailureSpec(method="sus")
    with pytest.raises(quadjax.ValidationError, match="flights"):
        R.FailureSpec(flights=50)


@pytest.mark.parametrize("method", ["mc", pytest.param("is", marks=pytest.mark.slow)])
def test_cli_failure_prob_writes_its_summary(method, tmp_path):
    out = tmp_path / method
    args = ["failure-prob", "--scenario", "2", "--duration", "0.5", "--event", "tilt:8",
            "--method", method, "--flights", "128", "--seed", "3", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == method and set(s) >= {"p", "ci_low", "ci_high", "flights"}
    assert 0 <= s["ci_low"] <= s["p"] <= s["ci_high"] <= 1
    assert s["flights"] >= 128 and (out / "estimate.png").exists()


def test_cli_failure_prob_auto_runs_subset_simulation_and_its_worst_replays(tmp_path, capsys):
    """The default method on a rare event of short flights: subset simulation (the pilot sees
    too few failures), its levels' thresholds rising to 0, a positive point inside its
    interval, every flight of the budget counted; the worst flight it saw replays to the
    margin it recorded."""
    out = tmp_path / "auto"
    args = ["failure-prob", "--scenario", "2", "--duration", "0.5", "--event", "tilt:12",
            "--flights", "400", "--seed", "3", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "subset" and s["requested"] == "auto" and "pilot" in s["reason"]
    thresholds = [lv["threshold"] for lv in s["levels"]]
    assert thresholds == sorted(thresholds) and thresholds[-1] == 0.0
    assert s["flights"] <= 400
    if s["p"] is not None:
        assert 0 < s["ci_low"] <= s["p"] <= s["ci_high"] < 1
    w = json.loads((out / "worst.json").read_text())
    assert w["margin_name"] == "max_tilt"
    capsys.readouterr()
    assert main(["simulate", "--replay", str(out / "worst.npz"), "--out", str(tmp_path / "r")]) == 0
    replay = json.loads((tmp_path / "r" / "summary.json").read_text())["replay"]
    assert replay["margin"] == pytest.approx(w["margin"], rel=1e-4, abs=1e-3)


def test_the_results_are_typed_and_their_folders_read_back(tmp_path):
    """failure-prob's and sensitivity's folders read back as the typed results they wrote;
    the fields also read by key, as summary.json names them."""
    out = tmp_path / "mc"
    args = ["failure-prob", "--scenario", "2", "--duration", "0.5", "--event", "tilt:8",
            "--method", "mc", "--flights", "128", "--seed", "3", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    r = quadjax.load_failure_probability(out)
    assert isinstance(r, quadjax.FailureProbability) and r.method == "mc"
    assert r["p"] == r.p and r.flights == 128 and "beta" not in r
    assert r.to_pandas()["flights"].tolist() == [128]
    with pytest.raises(quadjax.ValidationError, match="summary"):
        quadjax.load_failure_probability(tmp_path / "nothing")
