"""quadjax: a JAX-vectorised, differentiable simulator of the observer-based adaptive fuzzy
backstepping quadrotor controller of Yacef et al. (J Intell Robot Syst, 2016), under Dryden
gusts, powered by a Li-ion battery.

Curated API::

    flight = quadjax.simulate(1)                 # scenario 1, paper's gains
    quadjax.plot_flight(flight, "figs/")         # the paper's figures
    gust = quadjax.dryden_gust(key, 1000, 1e-3)  # (1000, 3) gust velocities [m/s]
    worst = quadjax.worst_case(2, quadjax.WorstCaseSpec(beta=4.75))  # the worst gust, by gradient

``import quadjax`` does not import matplotlib: :mod:`quadjax.app.plotting` loads when a figure
is asked for (``quadjax.app.plotting`` as an attribute imports it too). The module map is in
``docs/architecture.md``.
"""

import importlib

from quadjax._base.validation import ValidationError
from quadjax.analysis.battery_flight import flight_time
from quadjax.analysis.comparison import CompareResult, compare
from quadjax.analysis.elasticities import Sensitivity, SensitivitySpec, sensitivity
from quadjax.analysis.estimators import ProbabilityEstimate, estimate_probability
from quadjax.analysis.falsification import WorstCase, WorstCaseSpec
from quadjax.analysis.reliability import FailureProbability, FailureSpec, failure_probability
from quadjax.analysis.sweep import SweepResult, SweepSpec, run_sweep
from quadjax.analysis.tuning import TuneResult, TuneSpec, tune
from quadjax.app.animation import animate
from quadjax.app.api import Flight, build, plot_flight, simulate, worst_case
from quadjax.app.dashboard import explore_sweep
from quadjax.app.explorer import explore
from quadjax.app.inputs import load_battery, load_gains, save_gains
from quadjax.app.reports import (
    load_failure_probability,
    load_sensitivity,
    load_sweep,
    load_worst_case,
)
from quadjax.loop.closed_loop import Sample, rollout, rollout_jit
from quadjax.loop.disturbance import Disturbance
from quadjax.loop.metrics import Metrics
from quadjax.loop.scenarios import Scenario, get_scenario
from quadjax.models.battery_presets import PRESETS as BATTERY_PRESETS
from quadjax.models.controllers import CONTROLLERS, get_controller
from quadjax.models.discharge import discharge_to_cutoff
from quadjax.models.wind import dryden_gust, wind_params_from_altitude
from quadjax.params import (
    BatteryExtraction,
    BatteryParams,
    Gains,
    GustCoupling,
    InitialConditions,
    Integrator,
    ObserverXY,
    Params,
    PhysParams,
    RefDerivative,
    Saturation,
    SimConfig,
    WindParams,
)

__version__ = "0.1.0"

__all__ = [
    "BATTERY_PRESETS", "BatteryExtraction", "BatteryParams", "CONTROLLERS", "Disturbance",
    "FailureSpec", "Flight", "Gains", "SensitivitySpec", "SweepResult", "animate", "explore", "explore_sweep",
    "failure_probability", "FailureProbability", "Sensitivity", "WorstCase",
    "load_failure_probability", "load_sensitivity", "load_worst_case", "estimate_probability", "ProbabilityEstimate", "load_sweep", "plot_sweep", "WorstCaseSpec", "sensitivity", "worst_case",
    "GustCoupling", "InitialConditions", "Integrator", "Metrics", "ObserverXY", "Params",
    "PhysParams", "RefDerivative", "Sample", "Saturation", "Scenario", "SimConfig",
    "SweepSpec", "CompareResult", "compare", "TuneResult", "TuneSpec", "ValidationError", "tune", "WindParams", "build", "discharge_to_cutoff",
    "dryden_gust", "flight_time", "get_controller", "get_scenario", "load_battery",
    "load_gains", "plot_flight", "rollout", "rollout_jit", "run_sweep", "save_gains",
    "simulate", "wind_params_from_altitude",
]  # fmt: skip


def __getattr__(name):  # quadjax.app.plotting without importing matplotlib up front
    if name == "plotting":
        return importlib.import_module("quadjax.app.plotting")
    if name == "plot_sweep":
        return importlib.import_module("quadjax.app.plotting").plot_sweep
    raise AttributeError(f"module 'quadjax' has no attribute {name!r}")
