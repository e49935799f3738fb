r"""Parameters as frozen pytrees, with the paper's values (Yacef et al. 2016, Sec. 5) as defaults.

Traced parameters (everything a user may vary without recompiling: physical constants,
gains, wind, battery, reference parameters, initial conditions) are ``NamedTuple`` pytrees
of arrays. Static choices (step size, duration, integrator, saturation mode, which
subsystems run) live in :class:`SimConfig`, a frozen hashable dataclass that ``jax.jit``
takes as a static argument.

Subsystem order everywhere: ``i = 0..5`` is :math:`(\phi, \theta, \psi, z, x, y)`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import validation as v

SUBSYSTEMS = ("phi", "theta", "psi", "z", "x", "y")


class PhysParams(NamedTuple):
    """Quadrotor physical constants (docs/modelling.md §1). Scalars, SI units."""

    m: float = 0.486  # mass [kg]
    l: float = 0.25  # arm length [m]
    ix: float = 0.0038  # inertia [kg m^2]
    iy: float = 0.0038
    iz: float = 0.0076
    ir: float = 3.357e-5  # rotor inertia [kg m^2]
    b: float = 2.984e-5  # thrust coefficient [N s^2]
    d: float = 3.232e-7  # drag coefficient [N m s^2]
    g: float = 9.81  # gravity [m/s^2]
    f_max: float = 8.0  # rotor-force limit [N]

    def scale_inertia(self, fx, fy=None, fz=None) -> PhysParams:
        """Return a copy with (Ix, Iy, Iz) multiplied by per-axis factors."""
        fy = fx if fy is None else fy
        fz = fx if fz is None else fz
        return self._replace(ix=self.ix * fx, iy=self.iy * fy, iz=self.iz * fz)


def readonly(*values) -> np.ndarray:
    """A read-only float64 array, for the defaults of gains pytrees: class defaults are
    shared by every instance, so an in-place write (``g.c1 *= 2``, ``g.c1[4] = 8``) must fail
    instead of changing them."""
    a = np.asarray(values, dtype=np.float64)
    a.setflags(write=False)
    return a


#: The high-gain observer's gains (docs/modelling.md §3), the paper's values: every
#: controller's gains carry them (the observer is shared), with these defaults.
OBSERVER_K1 = readonly(8.0, 8.0, 5.0, 8.0, 8.0, 8.0)
OBSERVER_K2 = readonly(16.0, 16.0, 10.0, 16.0, 16.0, 16.0)


class Gains(NamedTuple):
    """The AFBC's gains (docs/modelling.md §2, :mod:`quadjax.models.controllers.afbc`) and the shared observer's
    (docs/modelling.md §3, k1 and k2), each an array of 6, one per subsystem."""

    c1: np.ndarray = readonly(0.3, 0.4, 1.0, 3.0, 5.0, 3.0)  # (6,) backstepping, position error
    c2: np.ndarray = readonly(0.6, 0.8, 2.0, 6.0, 10.0, 6.0)  # (6,) backstepping, velocity error
    gamma: np.ndarray = readonly(0.9, 0.9, 0.9, 1.8, 0.9, 0.9)  # (6,) fuzzy adaptation rate
    sigma1: np.ndarray = readonly(*[0.01] * 6)  # (6,) sigma-modification of Theta
    iota: np.ndarray = readonly(*[0.001] * 6)  # (6,) robust-term boundary layer
    eta: np.ndarray = readonly(*[0.03] * 6)  # (6,) robust-term adaptation rate
    sigma2: np.ndarray = readonly(*[0.01] * 6)  # (6,) sigma-modification of epsilon_hat
    k1: np.ndarray = OBSERVER_K1  # (6,) observer gain
    k2: np.ndarray = OBSERVER_K2  # (6,) observer gain


GAIN_NAMES = Gains._fields


class WindParams(NamedTuple):
    """Dryden gust (docs/modelling.md §4). Lengths [m], intensities [m/s], airspeed [m/s].

    Defaults are the paper's numbers (h = 3 put straight into the feet formulas); use
    :func:`quadjax.models.wind.wind_params_from_altitude` for the formulas with units handled.
    """

    l_u: float = 23.568
    l_v: float = 23.568
    l_w: float = 3.0
    sigma_u: float = 0.68
    sigma_v: float = 0.68
    sigma_w: float = 0.34
    airspeed: float = 3.4  # resolution: V = mean wind speed W20 for a near-hover vehicle
    scale: float = 1.0  # gust-scale factor (the paper's Fig. 10 looks like about 0.15)
    k_w: float = 1.0  # acceleration coupling [1/s] (resolution: a linear-drag reading)


# the paper's pack, from MATLAB's Li-ion default ratios on a 3.6 V, 1.55 Ah cell (see
# quadjax.models.battery_presets.PRESETS, which cites every preset)
_CELL_V, _CELL_Q = 3.6, 1.55


class BatteryParams(NamedTuple):
    """Li-ion pack from datasheet values **per cell**, in volts, amp-hours, ohms and amps,
    plus the cells in series and in parallel (docs/modelling.md §5; :mod:`quadjax.models.battery`).

    Defaults: the paper's 6S1P 21.6 V 1.55 Ah pack, with the datasheet points of MATLAB's
    Li-ion defaults (V_full = 1.164 V_nom, V_exp = 1.080 V_nom, Q_nom = 0.904 Q,
    Q_exp = 0.049 Q, R = 0.01 V_nom / Q, typical current Q / 2.3).
    """

    v_full: Any = 1.164 * _CELL_V  # fully charged voltage [V]
    v_exp: Any = 1.080 * _CELL_V  # end of the exponential zone [V]
    q_exp: Any = 0.049 * _CELL_Q  # charge at the end of the exponential zone [Ah]
    v_nom: Any = _CELL_V  # end of the nominal zone [V]
    q_nom: Any = 0.904 * _CELL_Q  # charge at the end of the nominal zone [Ah]
    q: Any = _CELL_Q  # rated capacity [Ah]
    r: Any = 0.01 * _CELL_V / _CELL_Q  # internal resistance [Ohm]
    i_typ: Any = _CELL_Q / 2.3  # the datasheet's typical discharge current [A]
    v_cutoff: Any = 3.0  # cut-off voltage [V]
    series: Any = 6.0  # cells in series
    parallel: Any = 1.0  # cells in parallel
    tau: Any = 30.0  # current-filter response time [s]
    kappa: Any = 0.8  # energy efficiency, I = P / (kappa V)
    soc0: Any = 100.0  # initial state of charge [%]


# Cited defaults of the realism options (SimConfig.sensor_noise, SimConfig.rotor_lag).
# Sensor noise, per channel (phi, theta, psi [rad], z, x, y [m]): the odometry sensor of the
# RotorS simulator (ETH Zurich ASL, rotors_simulator, as its MAV models configure it:
# noise_normal_position 0.01 m, noise_normal_quaternion 0.017, about 1 deg), typical of a
# motion-capture or a visual-inertial pose estimate.
SENSOR_STD_TYPICAL = (0.017, 0.017, 0.017, 0.01, 0.01, 0.01)
# The rate a pose estimate arrives at (motion capture and visual-inertial odometry deliver
# about 100 Hz): each noise sample is held for this period [s].
SENSOR_PERIOD_TYPICAL = 0.01
# Rotor time constant [s]: RotorS's motor model spins up with 0.0125 s and down with 0.025 s
# (its 2300 KV motors); one first-order constant takes the slower, 0.025 s.
ROTOR_TAU_TYPICAL = 0.025


class Realism(NamedTuple):
    """What a real vehicle adds to the paper's model, used only where ``SimConfig`` turns it
    on (off by default, so the paper's scenarios stay the paper's; :mod:`quadjax.loop.closed_loop`):
    Gaussian noise on the measured pose and a first-order lag of the rotor forces."""

    sensor_std: np.ndarray = readonly(*SENSOR_STD_TYPICAL)  # (6,) [rad, m] per channel
    sensor_period: Any = SENSOR_PERIOD_TYPICAL  # [s] a noise sample is held this long
    rotor_tau: Any = ROTOR_TAU_TYPICAL  # [s] rotor-force time constant


class InitialConditions(NamedTuple):
    """Initial plant and observer states (paper Sec. 5). Each (6,)."""

    x1: np.ndarray = readonly(0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
    x2: np.ndarray = readonly(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    x1hat: np.ndarray = readonly(0.0, 0.0, 0.179, 2.0, 0.0, 0.0)
    x2hat: np.ndarray = readonly(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class Params(NamedTuple):
    """Everything traced that one closed-loop flight depends on."""

    plant: PhysParams = PhysParams()  # the true vehicle
    nominal: PhysParams = PhysParams()  # the model the observer knows
    gains: Any = (
        Gains()
    )  # the controller's gains (the AFBC's by default; each controller's own type)
    wind: WindParams = WindParams()
    battery: BatteryParams = BatteryParams()
    init: InitialConditions = InitialConditions()
    reference: tuple = ()  # parameters of the reference function (a pytree)
    realism: Realism = Realism()  # sensor noise and rotor lag (where SimConfig turns them on)


class Integrator(str, enum.Enum):
    """Plant integrator (static)."""

    EULER = "euler"  # the paper's setting, the default
    RK4 = "rk4"


class Saturation(str, enum.Enum):
    """Rotor-force saturation to [0, F_max] (static)."""

    HARD = "hard"
    SMOOTH = "smooth"  # softplus-smoothed clip, for gradients


class RefDerivative(str, enum.Enum):
    """How the attitude loops get the rate of (phi_d, theta_d) (static)."""

    FILTER = "filter"  # resolution: 2nd-order command filter, wn = 20 rad/s, zeta = 1
    BACKWARD = "backward"  # backward difference (r_d(k) - r_d(k-1)) / dt


class ObserverXY(str, enum.Enum):
    """What drives the observer's x and y velocity estimates (static, docs/modelling.md §3)."""

    VIRTUAL = "virtual"  # the paper's Eq 37 (f5 = f6 = 0, g5 = g6 = 1): x2hat' = u5 + k2 e
    THRUST = "thrust"  # the plant's thrust expression at the estimated attitude


class BatteryExtraction(str, enum.Enum):
    """How the battery model's E0 and K come from the datasheet points (static)."""

    MATLAB = "matlab"  # Tremblay & Dessaint 2009, as MATLAB's battery block documents it
    ZERO_CURRENT = "zero_current"  # the rest curve passes through the points


class GustCoupling(str, enum.Enum):
    """How the gust enters the translational dynamics (static)."""

    ACCELERATION = "acceleration"  # resolution (default): w_{4..6} = k_w * gust
    KINEMATIC = "kinematic"  # position rate = velocity + gust


_CHOICES = {  # SimConfig's string choices: field -> enum
    "integrator": Integrator, "saturation": Saturation, "ref_derivative": RefDerivative,
    "coupling": GustCoupling, "observer_xy": ObserverXY, "battery_extraction": BatteryExtraction,
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings. Hashable: ``jax.jit`` compiles once per distinct config.

    Validated on construction (and so on every ``replace``): a bad value raises
    :class:`~quadjax._base.validation.ValidationError` naming the field; string choices become
    their enums.
    """

    controller: str = "afbc"  # a name of quadjax.models.controllers.CONTROLLERS
    dt: float = 1e-3  # step [s]
    duration: float = 60.0  # flight length [s]
    integrator: Integrator = Integrator.EULER
    saturation: Saturation = Saturation.HARD
    smooth_sharpness: float = 20.0  # [1/N], for Saturation.SMOOTH
    ref_derivative: RefDerivative = RefDerivative.FILTER
    filter_wn: float = 20.0  # command-filter natural frequency [rad/s]
    filter_zeta: float = 1.0
    wind: bool = False  # run the Dryden gust
    coupling: GustCoupling = GustCoupling.ACCELERATION
    observer_xy: ObserverXY = ObserverXY.VIRTUAL  # the paper's form; "thrust": the alternative
    battery_extraction: BatteryExtraction = BatteryExtraction.MATLAB
    voltage_sag: bool = False  # rotor-force limit scales with (V / V_full)^2
    sensor_noise: bool = False  # the observer measures the pose with Params.realism.sensor_std
    rotor_lag: bool = False  # rotor forces lag the commanded ones by Params.realism.rotor_tau
    record_every: int = 10  # record one sample every this many steps (0: record nothing)
    t_transient: float = 10.0  # metrics (rms, max) are taken over t >= t_transient
    divergence_bound: float = 1e3  # |state| above this (or non-finite) flags divergence
    max_tilt: float = 1.5707963267948966  # |roll| or |pitch| beyond this [rad]: flipped, diverged
    reference_period: float | None = None  # repeat the reference with this period [s]

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def replace(self, **changes) -> SimConfig:
        return dataclasses.replace(self, **changes)

    def __post_init__(self):
        for name, choices in _CHOICES.items():
            object.__setattr__(self, name, v.check_choice(name, getattr(self, name), choices))
        if not isinstance(self.controller, str) or not self.controller:
            v.fail("controller", self.controller, "a controller name")
        object.__setattr__(self, "dt", v.check_range("dt", self.dt, 1e-6, 0.02, hi_open=False))
        duration = v.check_range("duration", self.duration, 0.0, 1e6, lo_open=True, hi_open=False)
        object.__setattr__(self, "duration", duration)
        if self.duration < self.dt:
            v.fail("duration", self.duration, f"at least one step (>= dt = {self.dt})")
        if (
            isinstance(self.record_every, bool)
            or not isinstance(self.record_every, (int, np.integer))
            or self.record_every < 0
        ):
            v.fail("record_every", self.record_every, "a non-negative integer")
        object.__setattr__(self, "record_every", int(self.record_every))
        for name in ("wind", "voltage_sag", "sensor_noise", "rotor_lag"):
            v.check_bool(name, getattr(self, name))
        v.check_range("t_transient", self.t_transient, 0.0, math.inf)
        for name in ("smooth_sharpness", "filter_wn", "filter_zeta", "divergence_bound"):
            v.check_positive(name, getattr(self, name))
        v.check_range("max_tilt", self.max_tilt, 0.0, math.pi, lo_open=True, hi_open=False)
        if self.reference_period is not None:
            v.check_positive("reference_period", self.reference_period)


def as_arrays(tree, dtype=None):
    """Every leaf of a params pytree as a JAX array of ``dtype`` (default: JAX's float)."""
    dtype = dtype or jnp.result_type(float)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), tree)


#: The realism levels a run trains at and every set is judged at: the paper's model, the cited
#: sensor noise and rotor lag (quadjax.params.SENSOR_STD_TYPICAL, ROTOR_TAU_TYPICAL), and a
#: stress level: three times the cited noise and twice the rotor time constant (50 ms).
REALISM = {
    "off": None,
    "cited": Realism(),
    "harsh": Realism(
        sensor_std=3 * np.asarray(SENSOR_STD_TYPICAL), rotor_tau=2 * ROTOR_TAU_TYPICAL
    ),
}
