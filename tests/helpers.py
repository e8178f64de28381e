"""Shared pieces of the test suite: scenario builders, finite differences, and an
independent NumPy/SciPy model of the paper's closed loop without the network.

Everything "expected" in the suite comes from here or from SciPy, never from the code
under test: the plant (27), the controller realisation of (30), ``Abar`` and ``br`` of
(4) are written out by hand from the paper.

Compile-time budget: every distinct static configuration costs a JIT compile, so the
tests reuse a few canonical configurations (``nominal_scenario``, ``adaptive_scenario``)
and the jit-compiled :data:`build_jit`; ``nmp_jax.simulate`` is itself ``filter_jit``-ed
and caches on the loop's static structure, so equal configurations share one compile
across test modules of the same worker process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Iterator

import equinox as eqx
import jax
import numpy as np
import scipy.integrate

import nmp_jax as nj

jax.config.update("jax_enable_x64", True)

# --------------------------------------------------------------------------------------
# The paper's numbers, written out by hand (the paper's Sections 5 and 2)
# --------------------------------------------------------------------------------------

#: Abar and br of (4) for the example (the paper's Section 5)
ABAR = np.array([[-1.0, -1.0, 1.6], [2.0, 1.0, 0.0], [-1.0, 0.0, -2.6]])
BR = np.array([-1.0, 0.0, 1.0])
CY = np.array([1.0, 0.0, 0.0])
#: error-dynamics matrices of (19)-(20): bbar = [bm; 0; 0], B = [0; I; 0]
BBAR = np.array([1.0, 0.0, 0.0])
BZ = np.array([0.0, 1.0, 0.0])
CBAR = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
#: the controller (30) in form (3): -(s+1)/(s+2.6) = -1 + 1.6/(s+2.6)
AC, BC, CC, DC = -2.6, 1.0, 1.6, -1.0

TS = 0.01  # the default sample period
X0 = np.array([0.3, -0.5, 0.8])  # a plant initial state that excites the nonlinearity
SINE_AMPLITUDE, SINE_PERIOD = 1.0, 3.0


def plant27(x: np.ndarray, u: float) -> np.ndarray:
    """Right-hand side of the example plant (27), by hand."""
    xi, z1, z2 = x
    return np.array(
        [
            -2.0 * xi - 0.9 * z1 - 0.5 * z2 + u,
            0.9 * z1 + 0.1 * z1 * z2**2 + 1.7 * xi,
            -3.0 * z2 + z1 + xi,
        ]
    )


def delta1_formula(x):
    """Stated uncertainty Delta1 = 0.1 z1 - 0.5 z2 (the paper's Section 5)."""
    _, z1, z2 = x
    return 0.1 * z1 - 0.5 * z2


def delta2_formula(x):
    """Stated uncertainty Delta2 = 0.1 z1 z2^2 - 0.1 z1 - 0.3 xi."""
    xi, z1, z2 = x
    return 0.1 * z1 * z2**2 - 0.1 * z1 - 0.3 * xi


def sine_command(amplitude: float = SINE_AMPLITUDE, period: float = SINE_PERIOD):
    """``yc(t) = A sin(2 pi t / P)`` in NumPy (independent of nmp_jax.Command)."""
    return lambda t: amplitude * np.sin(2.0 * np.pi * t / period)


def sigmoid(x, a=1.0):
    return 1.0 / (1.0 + np.exp(-a * np.asarray(x)))


# --------------------------------------------------------------------------------------
# Scenario builders
# --------------------------------------------------------------------------------------

_SECTIONS = ("network", "observer", "compensator", "simulation", "plant", "command")
_SIM_SHORTHANDS = ("t1", "solver", "substeps", "adaptive", "rtol", "atol", "save_every",
                   "divergence_bound", "max_steps")  # fmt: skip


def paper_scenario(**overrides) -> nj.Scenario:
    """``nmp_jax.Scenario()`` (the paper's Section 5) with overrides.

    Keys are :class:`nmp_jax.Scenario` fields; for the sections ``network``,
    ``observer``, ``compensator``, ``simulation``, ``plant`` and ``command`` a *dict*
    replaces only the named fields of the default. ``t1``, ``solver``, ``substeps`` ...
    are shorthands for ``simulation={...}``.
    """
    base = nj.Scenario()
    sim = {k: overrides.pop(k) for k in _SIM_SHORTHANDS if k in overrides}
    if sim:
        overrides["simulation"] = {**overrides.get("simulation", {}), **sim}
    kwargs = {}
    for name, value in overrides.items():
        if name in _SECTIONS and isinstance(value, dict):
            value = dataclasses.replace(getattr(base, name), **value)
        kwargs[name] = value
    return dataclasses.replace(base, **kwargs)


#: ``nmp_jax.build`` compiled once per static configuration
build_jit = eqx.filter_jit(nj.build)


def simulate_scenario(scenario: nj.Scenario, *, network_enabled: bool | None = None) -> nj.Result:
    """``simulate(build(scenario))``, with a jit-compiled build."""
    loop = build_jit(scenario, network_enabled=network_enabled)
    return nj.simulate(loop, scenario.simulation)


NOMINAL_T1 = 4.0


def nominal_scenario(*, compensator: bool = True, **overrides) -> nj.Scenario:
    """The loop without the network: a smooth ODE (sine command, nonzero x0)."""
    kw = dict(
        command=nj.Command("sine", SINE_AMPLITUDE, SINE_PERIOD),
        network={"enabled": False},
        compensator={"enabled": compensator},
        plant_x0=X0,
        t1=NOMINAL_T1,
    )
    kw.update(overrides)
    return paper_scenario(**kw)


ADAPTIVE_T1 = 5.0
#: nonzero initial output weights, so that u_NN (and every adaptive law) acts from t = 0
ADAPTIVE_M0 = 0.5 * np.random.default_rng(2002).uniform(-1.0, 1.0, 11)


def adaptive_scenario(**overrides) -> nj.Scenario:
    """The paper's adaptive loop (square command, NN on, compensator on), 5 s."""
    kw = dict(t1=ADAPTIVE_T1)
    kw.update(overrides)
    return paper_scenario(**kw)


# --------------------------------------------------------------------------------------
# Finite differences
# --------------------------------------------------------------------------------------


def central_fd(f: Callable, x, h) -> np.ndarray:
    """Central finite-difference gradient (or Jacobian, for vector ``f``) of ``f`` at ``x``.

    ``h`` is a scalar or an array of the shape of ``x`` (one step per entry). The result
    has shape ``x.shape + f(x).shape``.
    """
    x = np.asarray(x, dtype=float)
    h = np.broadcast_to(np.asarray(h, dtype=float), x.shape)
    out = None
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h[idx]
        d = (np.asarray(f(x + e), float) - np.asarray(f(x - e), float)) / (2.0 * h[idx])
        if out is None:
            out = np.zeros(x.shape + d.shape)
        out[idx] = d
    return out


# --------------------------------------------------------------------------------------
# An independent model of the nominal loop (no network)
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class NominalLoopODE:
    """The paper's loop with ``u_NN = 0``, in NumPy.

    Plant (27), controller (3) with ``Ac, bc, cc, dc`` of (30), reference model (4) with
    the hand-written ``Abar``, ``br``; the compensator (24) and the observer matrices are
    taken from a built loop (they are *designed* by the library; their design is tested
    separately in test_compensator / test_linear).

    State ``w = [plant (3), xc (1), x_l (3), E_hat (ne), x_dc (nd)]``.
    """

    command: Callable[[float], float]
    obs_A: np.ndarray
    obs_K: np.ndarray
    obs_C: np.ndarray
    A_dc: np.ndarray | None = None
    B_dc: np.ndarray | None = None
    c_dc: np.ndarray | None = None
    d_dc: np.ndarray | None = None

    @classmethod
    def from_loop(cls, loop: nj.ClosedLoop, command: Callable[[float], float]) -> NominalLoopODE:
        obs = loop.observer
        kw = dict(
            command=command,
            obs_A=np.asarray(obs.A),
            obs_K=np.asarray(obs.K),
            obs_C=np.asarray(obs.C),
        )
        if loop.compensator is not None:
            c = loop.compensator
            kw.update(
                A_dc=np.asarray(c.A_dc),
                B_dc=np.asarray(c.B_dc),
                c_dc=np.asarray(c.c_dc),
                d_dc=np.asarray(c.d_dc),
            )
        return cls(**kw)

    @property
    def nd(self) -> int:
        return 0 if self.A_dc is None else self.A_dc.shape[0]

    @property
    def ne(self) -> int:
        return self.obs_A.shape[0]

    def initial(self, plant_x0) -> np.ndarray:
        w = np.zeros(3 + 1 + 3 + self.ne + self.nd)
        w[:3] = plant_x0
        return w

    def unpack(self, w):
        i = 0
        parts = []
        for n in (3, 1, 3, self.ne, self.nd):
            parts.append(w[i : i + n])
            i += n
        return parts

    def signals(self, t: float, w: np.ndarray) -> dict:
        x, xc, xl, E_hat, xdc = self.unpack(w)
        yc = self.command(t)
        y, y_ref = x[0], CY @ xl
        e = yc - y
        u_ec = CC * xc[0] + DC * e
        z = np.array([y_ref - y, xl[2] - xc[0]])
        if self.nd:
            u_dc = self.c_dc @ xdc + self.d_dc @ z
            z_obs = np.concatenate([z, xdc])
        else:
            u_dc = 0.0
            z_obs = z
        u = u_ec - u_dc  # (12) and (23) with u_NN = 0
        E = xl - np.array([x[0], x[1], xc[0]])  # (18)
        if self.nd:
            E = np.concatenate([E, xdc])
        return dict(
            x=x.copy(),
            yc=yc,
            y=y,
            y_ref=y_ref,
            u=u,
            u_ec=u_ec,
            u_dc=u_dc,
            z=z,
            z_obs=z_obs,
            E=E,
            E_hat=E_hat,
        )

    def __call__(self, t: float, w: np.ndarray) -> np.ndarray:
        x, xc, xl, E_hat, xdc = self.unpack(w)
        s = self.signals(t, w)
        parts = [
            plant27(x, s["u"]),
            np.array([AC * xc[0] + BC * (s["yc"] - s["y"])]),
            ABAR @ xl + BR * s["yc"],
            self.obs_A @ E_hat + self.obs_K @ (s["z_obs"] - self.obs_C @ E_hat),
        ]
        if self.nd:
            parts.append(self.A_dc @ xdc + self.B_dc @ s["z"])
        return np.concatenate(parts)

    def solve(
        self, plant_x0, t_eval, *, rtol=1e-10, atol=1e-12, method="DOP853", events=None
    ) -> dict:
        """Integrate with ``scipy.integrate.solve_ivp``; signals at ``t_eval`` (arrays).

        With ``events`` the solution object is returned as ``out["sol"]``.
        """
        t_eval = np.asarray(t_eval, float)
        sol = scipy.integrate.solve_ivp(
            self, (0.0, float(t_eval[-1])), self.initial(plant_x0), method=method,
            t_eval=t_eval, rtol=rtol, atol=atol, events=events,
        )  # fmt: skip
        if events is not None:
            return {"sol": sol}
        assert sol.success, sol.message
        rows = [self.signals(t, sol.y[:, i]) for i, t in enumerate(sol.t)]
        return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def reference_step_response(t, amplitude=1.0):
    """Closed-form unit-step response of (1 - s)/(s^2 + 1.6 s + 1).

    Poles -0.8 +/- 0.6j; y(0) = 0, y'(0+) = lim s^2 Y(s) = -1, so
    y(t) = 1 - exp(-0.8 t) (cos 0.6 t + 3 sin 0.6 t).
    """
    t = np.asarray(t, float)
    return amplitude * (1.0 - np.exp(-0.8 * t) * (np.cos(0.6 * t) + 3.0 * np.sin(0.6 * t)))


def sorted_eigs(A) -> np.ndarray:
    ev = np.linalg.eigvals(np.asarray(A, float))
    return ev[np.lexsort((np.round(ev.imag, 9), np.round(ev.real, 9)))]


def match_multisets(a, b) -> float:
    """Largest distance in the best greedy matching of two complex multisets."""
    a, b = list(np.asarray(a, complex)), list(np.asarray(b, complex))
    assert len(a) == len(b)
    worst = 0.0
    for x in a:
        j = int(np.argmin([abs(x - y) for y in b]))
        worst = max(worst, abs(x - b[j]))
        b.pop(j)
    return worst


def loop_state(loop: nj.ClosedLoop, **parts) -> nj.LoopState:
    """``loop.initial_state()`` with some parts replaced (arrays)."""
    x = loop.initial_state()
    for name, value in parts.items():
        x = eqx.tree_at(lambda s, name=name: getattr(s, name), x, jax.numpy.asarray(value, float))
    return x


def central_fd_richardson(f: Callable, x, h) -> np.ndarray:
    """Central differences with one Richardson step: ``(4 D(h/2) - D(h)) / 3``.

    Truncation error O(h^4), so ``h`` can be large enough to keep round-off small.
    """
    d1 = central_fd(f, x, h)
    d2 = central_fd(f, x, np.asarray(h, float) / 2)
    return (4.0 * d2 - d1) / 3.0


# --------------------------------------------------------------------------------------
# Bad inputs: one table, used by the API tests (test_scenario.py) and the command-line
# tests (test_reliability.py). Each is independently bad; see the checks beside them.
# --------------------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")
NO_COMP = {"enabled": False}
# an observer gain that destabilises Abar - K Cbar (checked below with numpy)
BAD_K = [[-5.0, 0.0], [0.0, 0.0], [0.0, 0.0]]

# (id, data, expected key, a fragment of the message)
BAD_DICTS = [
    ("unknown-section", {"plnt": {"xi_xi": -2.0}}, "plnt", "unknown section"),
    ("unknown-key", {"network": {"Fgain": 1.0}}, "network.Fgain", "unknown key"),
    ("section-not-table", {"network": 3}, "network", "table"),
    ("array-of-tables", {"network": [{"F": 1.0}]}, "network", "table"),
    ("type-float", {"simulation": {"t1": "long"}}, "simulation.t1", "number"),
    ("type-int", {"network": {"hidden": 2.5}}, "network.hidden", "integer"),
    ("type-bool", {"network": {"enabled": 1}}, "network.enabled", "true or false"),
    ("type-str", {"command": {"kind": 3}}, "command.kind", "string"),
    ("type-matrix", {"network": {"N0": "abc"}}, "network.N0", "matrix"),
    ("ragged-matrix", {"network": {"N0": [[1.0, 2.0], [3.0]]}}, "network.N0", "matrix"),
    ("matrix-given-vector", {"network": {"N0": [1.0, 2.0]}}, "network.N0", "2-D"),
    # NumPy reads a bool as 0 or 1: a vector or matrix of them is refused as a scalar is
    ("vector-of-bools", {"plant": {"initial_state": [True, False, False]}}, "plant.initial_state", "numbers"),
    ("matrix-with-a-bool", {"network": {"N0": [[1.0, True]]}}, "network.N0", "numbers"),
    # a denominator whose leading coefficient is tiny overflows the realisation
    ("controller-overflows", {"controller": {"num": [-1.0, -1.0], "den": [1e-300, 2.6]}}, "controller", "not finite"),
    ("shape-K", {"observer": {"K": [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]}}, "observer.K", "(6, 5)"),
    ("shape-K-nocomp", {"observer": {"K": [[1.0]]}, "compensator": NO_COMP}, "observer.K", "(3, 2)"),
    ("shape-Q", {"lyapunov": {"Q": np.eye(3).tolist()}}, "lyapunov.Q", "(6, 6)"),
    ("shape-N0", {"network": {"N0": np.zeros((5, 10)).tolist()}}, "network.N0", "(6, 10)"),
    ("shape-M0", {"network": {"M0": [0.0] * 10}}, "network.M0", "11"),
    ("nan-float", {"network": {"F": NAN}}, "network.F", "finite"),
    ("inf-float", {"simulation": {"t1": INF}}, "simulation.t1", "finite"),
    ("-inf-plant", {"plant": {"xi_z1": -INF}}, "plant.xi_z1", "finite"),
    ("nan-matrix", {"observer": {"K": [[NAN, 0.0], [0.0, 0.0], [0.0, 0.0]]}, "compensator": NO_COMP}, "observer.K", "finite"),
    ("F-zero", {"network": {"F": 0.0}}, "network.F", "> 0"),
    ("F-negative", {"network": {"F": -1.0}}, "network.F", "> 0"),
    ("G-zero", {"network": {"G": 0.0}}, "network.G", "> 0"),
    ("G-negative", {"network": {"G": -3.0}}, "network.G", "> 0"),
    ("k-negative", {"network": {"k": -0.1}}, "network.k", ">= 0"),
    ("delay-not-multiple", {"network": {"delay": 0.015}}, "network.delay", "multiple"),
    ("delay-below-Ts", {"network": {"delay": 0.004}}, "network.delay", "multiple"),
    ("delay-vs-sample-period", {"simulation": {"sample_period": 0.03}}, "network.delay", "multiple"),
    ("window-below-order", {"network": {"window": 2}}, "network.window", "plant order"),
    ("t1-zero", {"simulation": {"t1": 0.0}}, "simulation.t1", "> 0"),
    ("t1-negative", {"simulation": {"t1": -1.0}}, "simulation.t1", "> 0"),
    ("Q-negative", {"lyapunov": {"Q": (-np.eye(3)).tolist()}, "compensator": NO_COMP}, "lyapunov.Q", "positive definite"),
    ("Q-indefinite", {"lyapunov": {"Q": [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, "compensator": NO_COMP}, "lyapunov.Q", "positive definite"),
    ("Q-nonsymmetric", {"lyapunov": {"Q": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, "compensator": NO_COMP}, "lyapunov.Q", "positive definite"),
    ("observer-K-unstable", {"observer": {"K": BAD_K}, "compensator": NO_COMP}, "observer.K", "Hurwitz"),
    ("observer-speed-one", {"observer": {"speed": 1.0}}, "observer.speed", "!= 1"),
    ("type-Q", {"lyapunov": {"Q": "identity"}}, "lyapunov.Q", "matrix"),
    ("type-K", {"observer": {"K": 3.0}}, "observer.K", "2-D"),
    ("type-M0", {"network": {"M0": "zeros"}}, "network.M0", "vector"),
    ("shape-M0-matrix", {"network": {"M0": [[0.0] * 11]}}, "network.M0", "1-D"),
    ("unknown-solver", {"simulation": {"solver": "rk5"}}, "simulation.solver", "one of"),
    ("adaptive-rk4", {"simulation": {"adaptive": True}}, "simulation.solver", "error estimate"),
    ("unknown-command", {"command": {"kind": "triangle"}}, "command.kind", "one of"),
    ("unknown-variant", {"observer": {"variant": "exact"}}, "observer.variant", "one of"),
    ("sample-period-zero", {"simulation": {"sample_period": 0.0}}, "simulation.sample_period", "> 0"),
    ("substeps-zero", {"simulation": {"substeps": 0}}, "simulation.substeps", ">= 1"),
    ("substeps-huge", {"simulation": {"substeps": 10**6}}, "simulation.substeps", "at most"),
    ("t1-not-multiple", {"simulation": {"t1": 0.005}}, "simulation.t1", "whole number"),
    ("t1-huge", {"simulation": {"t1": 1e300}}, "simulation.t1", "32-bit"),
    ("sample-period-tiny", {"simulation": {"sample_period": 1e-308}}, "simulation.t1", "32-bit"),  # found by fuzzing
    # K + 1 = 2**31 samples: the int32 count wrapped (a review, session 25)
    ("samples-past-int32", {"simulation": {"t1": 2.0**31 - 1, "sample_period": 1.0,
                                           "save_every": 2**31 - 1}}, "simulation.t1", "32-bit"),
    ("bound-minus-inf", {"simulation": {"divergence_bound": -INF}}, "simulation.divergence_bound", "finite"),
    ("delay-over-tiny-period", {"simulation": {"sample_period": 1e-308, "t1": 1e-306}}, "network.delay", "sample periods"),
    ("save-every-not-divisor", {"simulation": {"save_every": 7}}, "simulation.save_every", "divide"),
    ("hidden-zero", {"network": {"hidden": 0}}, "network.hidden", ">= 1"),
    ("hidden-huge", {"network": {"hidden": 10**9}}, "network.hidden", "weights"),
    ("window-huge", {"network": {"window": 10**6}}, "network.window", "weights"),
    # found by a review in session 23: integers past int64 were internal errors
    ("hidden-past-int64", {"network": {"hidden": 10**20}}, "network.hidden", "weights"),
    ("seed-past-int64", {"network": {"init_seed": 2**64}}, "network.init_seed", "[0, 2**31)"),
    ("max-steps-past-int64", {"simulation": {"solver": "dopri5", "adaptive": True, "max_steps": 10**30}}, "simulation.max_steps", "at most"),
    ("delay-huge", {"network": {"delay": 1e5}}, "network.delay", "sample periods"),
    ("buffer-huge", {"network": {"delay": 1e3, "window": 1000}}, "network.delay", "ring buffer"),
    ("command-period-zero", {"command": {"period": 0.0}}, "command.period", "> 0"),
    ("amplitude-nan", {"command": {"amplitude": NAN}}, "command.amplitude", "finite"),
    ("x0-shape", {"plant": {"initial_state": [1.0]}}, "plant.initial_state", "3"),
    ("x0-inf", {"plant": {"initial_state": [INF, 0.0, 0.0]}}, "plant.initial_state", "finite"),
    ("noise-negative", {"disturbance": {"noise_std": -1.0}}, "disturbance.noise_std", ">= 0"),
    ("saturation-zero", {"disturbance": {"saturation": 0.0}}, "disturbance.saturation", "> 0"),
    ("fault-coefficient", {"fault": {"coefficient": "nope", "time": 1.0}}, "fault.coefficient", "one of"),
    ("fault-without-coefficient", {"fault": {"time": 1.0}}, "fault", "coefficient"),
    ("model-b-zero", {"model": {"b": 0.0}}, "model.b", "nonzero"),
    ("model-F0-not-square", {"model": {"F0": [[1.0, 2.0]]}}, "model.F0", "square"),
    ("controller-improper", {"controller": {"num": [1.0, 1.0, 1.0], "den": [1.0, 2.6]}}, "controller.num", "improper"),
    ("controller-half", {"controller": {"den": [1.0, 2.6]}}, "controller", "both num and den"),
    ("compensator-partial", {"compensator": {"A": [[1.0]]}}, "compensator", "all of A, B, c, d"),
    ("lqr-R-zero", {"compensator": {"lqr_R": 0.0}}, "compensator.lqr_R", "> 0"),
    # its computed L has entries near 1e289 and eigenvalues to +9e144 (numpy); before
    # session 24 the unbalanced Lyapunov test passed it, and the observer check blamed
    # observer.speed, a key the file never set; since session 26 the LQR's Riccati
    # solve is found not to converge, before L is tested
    ("lqr-R-tiny", {"compensator": {"enabled": True, "lqr_R": 1e-300}}, "compensator", "did not converge"),
    # Newton-Kleinman's small entries are wrong there (componentwise residual 0.7) while
    # the residual relative to the largest term is 1e-16; before session 26 it passed
    # as a solution and "L of (26) is not Hurwitz" was the verdict
    ("ltr-q-huge", {"compensator": {"enabled": True, "ltr_q": 1e14}}, "compensator", "did not converge"),
    ("init-seed-huge", {"network": {"init_seed": 2**40}}, "network.init_seed", "2**31"),
]  # fmt: skip

# controllers that do not stabilise the design model (Abar not Hurwitz, checked below)
BAD_CONTROLLERS = [
    (
        "tf-wrong-sign",
        {"controller": {"num": [1.0, 1.0], "den": [1.0, 2.6]}},
        (-2.6, 1.0, -1.6, 1.0),
    ),
    (
        "ss-wrong-dc",
        {"controller": {"Ac": [[-2.6]], "bc": [1.0], "cc": [1.6], "dc": 1.0}},
        (-2.6, 1.0, 1.6, 1.0),
    ),
    (
        "ss-unstable-Ac",
        {"controller": {"Ac": [[0.5]], "bc": [0.0], "cc": [0.0], "dc": -1.0}},
        (0.5, 0.0, 0.0, -1.0),
    ),
]


# explicit compensator A = 1 (unstable), B = c = d = 0: L = diag(Abar, 1), not Hurwitz
UNSTABLE_COMP = {"A": [[1.0]], "B": [[0.0, 0.0]], "c": [0.0], "d": [0.0, 0.0]}


MALFORMED_TOML = {
    "bad-header": "[network\nF = 1.0",
    "bad-value": "[network]\nF = = 2.0",
    "unterminated-string": 'x = "unterminated',
    "duplicate-key": "[network]\nF = 1.0\nF = 2.0",
    "binary": "\x00\x01\x02",
}


def toml_value(v) -> str:
    """A Python value as a TOML value (floats keep TOML's ``nan`` / ``inf``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == INF else "-inf" if v == -INF else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict) -> str:
    """A plain dict of sections as TOML text (scalars at the top, then the tables)."""
    top = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    tables = [
        f"[{k}]\n" + "".join(f"{kk} = {toml_value(vv)}\n" for kk, vv in v.items())
        for k, v in data.items()
        if isinstance(v, dict)
    ]
    return "\n".join(top + tables) + "\n"


def assert_same_runs(a: dict, b: dict, rtol: float = 0.0) -> None:
    """Equal per-run sweep results; bitwise by default. Across batch sizes (chunking,
    sharding) XLA vectorises differently, which moves the last bits: ``rtol=1e-12``."""
    assert set(a) == set(b)
    for k in a:
        if rtol and np.issubdtype(a[k].dtype, np.floating):
            np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=1e-14, err_msg=k)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def assert_same_summary(a, b, rtol: float = 0.0, where: str = "summary") -> None:
    """Equal sweep summaries (nested JSON values): the same keys, lengths, strings and
    integers; floats within ``rtol`` (bitwise by default), as in `assert_same_runs`."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (where, a.keys() ^ b.keys())
        for k in a:
            assert_same_summary(a[k], b[k], rtol, f"{where}[{k!r}]")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_summary(x, y, rtol, f"{where}[{i}]")
    elif isinstance(a, float) and rtol:
        assert isinstance(b, float), (where, a, b)
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-14, err_msg=where)
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


@contextlib.contextmanager
def compiled_programs() -> Iterator[list[str]]:
    """The names of the programs XLA compiles inside the ``with`` block (``jit(f)``),
    from JAX's own compile events."""
    names: list[str] = []

    def listen(event, duration, *, fun_name="", **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(str(fun_name))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


#: what the design's steps run: linear solves (Lyapunov, Sylvester, Newton-Kleinman's
#: Riccati), QR (the observer gain), symmetric eigenvalues (the design checks)
DESIGN_PRIMITIVES = {"lu", "triangular_solve", "qr", "eigh"}


def program_primitives(fn: Callable, *args) -> dict[str, set[str]]:
    """The programs that ``fn(*args)`` calls at its top level, by name (``jit`` of
    ``f``: ``"f"``), each with the primitives it runs, loops and branches included."""

    def walk(jaxpr, out: set[str]) -> set[str]:
        for eqn in jaxpr.eqns:
            out.add(eqn.primitive.name)
            for p in eqn.params.values():
                for sub in p if isinstance(p, tuple | list) else (p,):
                    if hasattr(sub, "eqns"):  # a Jaxpr
                        walk(sub, out)
                    elif hasattr(getattr(sub, "jaxpr", None), "eqns"):  # a ClosedJaxpr
                        walk(sub.jaxpr, out)
        return out

    top = jax.make_jaxpr(fn)(*args).jaxpr
    return {
        e.params["name"]: walk(e.params["jaxpr"].jaxpr, set())
        for e in top.eqns
        if "jaxpr" in e.params and "name" in e.params
    }


# --------------------------------------------------------------------------------------
# Bad input through the Python API (found by a review in session 19): what a researcher
# may pass from a notebook. Each is ``(name, call, exception, key)``: ``key`` is the
# ScenarioError's key, or for another exception the argument its message names in
# backticks. A call here never compiles a simulation (refused before that).
# --------------------------------------------------------------------------------------

_R = dataclasses.replace
_SC = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))


def _net(**kw) -> nj.Scenario:
    return _R(_SC, network=_R(_SC.network, **kw))


def _sub(section: str, **kw) -> nj.Scenario:
    return _R(_SC, **{section: _R(getattr(_SC, section), **kw)})


def _objective(sc: nj.Scenario = _SC, names=("F",), **kw) -> nj.Objective:
    sc, tun = nj.resolve_tunables(sc, list(names))
    return nj.Objective(sc, tuple(tun), **kw)


def loop_parts(loop: nj.ClosedLoop) -> dict:
    """The parts of a built loop that ``nj.assemble`` takes as keyword arguments (all
    but the sizes and the design arguments)."""
    names = ("plant", "model", "controller", "command", "network", "M0", "N0")
    return {name: getattr(loop, name) for name in names}


def _assemble(sc: nj.Scenario, disturbance: nj.Disturbance) -> nj.ClosedLoop:
    """``nj.assemble`` of the parts of ``sc``'s loop, with ``disturbance``."""
    return nj.assemble(
        **loop_parts(nj.build(sc)), sample_period=sc.sample_period,
        delay_steps=sc.delay_steps, window=sc.network.window, disturbance=disturbance,
    )  # fmt: skip


#: the paper's design model (28) as a plant, with one extra stable mode (order 3)
_EXTRA_MODE_PLANT = nj.LinearNormalFormPlant(
    [[1.0]], [2.0], [-1.0], [-2.0], 1.0, F_extra=[[-1.0]], g_extra=[0.1], h_extra=[0.1]
)
_P = nj.Perturbation("plant.z1_z1", relative=0.1)
_THETA_F = {"network.F": np.log(10.0)}

BAD_PYTHON: list[tuple[str, Callable[[], object], type, str]] = [
    # static settings: an array there broke every later nj.run of the process
    ("t1-array", lambda: nj.SimulationConfig(t1=jax.numpy.asarray(0.2)), ValueError, "t1"),
    ("rtol-negative", lambda: nj.SimulationConfig(rtol=-1.0), ValueError, "rtol"),
    ("adaptive-int", lambda: nj.SimulationConfig(solver="tsit5", adaptive=1), ValueError,
     "adaptive"),
    ("saved-too-many", lambda: nj.run(_R(_SC, simulation=nj.SimulationConfig(t1=1e6))),
     nj.ScenarioError, "simulation.save_every"),
    # found by a review in session 24: broadcast, dropped or an error from inside JAX
    ("lnfp-g0-short", lambda: nj.LinearNormalFormPlant(np.eye(2), [1.0], [0.0, 1.0], [-1.0], 1.0),
     ValueError, "g0"),
    ("lnfp-h0-short", lambda: nj.LinearNormalFormPlant(np.eye(2), [0.0, 1.0], [1.0], [-1.0], 1.0),
     ValueError, "h0"),
    ("lnfp-F0-not-square", lambda: nj.LinearNormalFormPlant([[1.0, 2.0]], [1.0], [1.0], [-1.0], 1.0),
     ValueError, "F0"),
    ("lnfp-a-empty", lambda: nj.LinearNormalFormPlant(1.0, 1.0, -2.0, [], 1.0), ValueError, "a"),
    ("lnfp-b-vector", lambda: nj.LinearNormalFormPlant(1.0, 1.0, -2.0, [-2.0], [1.0, 2.0]),
     ValueError, "b"),
    ("lnfp-b-zero", lambda: nj.LinearNormalFormPlant(1.0, 1.0, -2.0, [-2.0], 0.0), ValueError, "b"),
    ("lnfp-g-extra-alone", lambda: nj.LinearNormalFormPlant(1.0, 1.0, -2.0, [-2.0], 1.0, g_extra=[5.0]),
     ValueError, "g_extra"),
    ("lnfp-F-extra-not-square", lambda: nj.LinearNormalFormPlant(
        1.0, 1.0, -2.0, [-2.0], 1.0, F_extra=[[-1.0, -1.0]], g_extra=[1.0], h_extra=[1.0]),
     ValueError, "F_extra"),
    ("lnfp-g-extra-short", lambda: nj.LinearNormalFormPlant(
        1.0, 1.0, -2.0, [-2.0], 1.0, F_extra=-np.eye(2), g_extra=[1.0], h_extra=[1.0, 1.0]),
     ValueError, "g_extra"),
    ("sample-period-0", lambda: nj.Scenario(sample_period=0), nj.ScenarioError,
     "simulation.sample_period"),
    ("sample-period-array", lambda: nj.Scenario(sample_period=jax.numpy.asarray(0.01)),
     nj.ScenarioError, "simulation.sample_period"),
    ("hidden-float", lambda: nj.NetworkConfig(hidden=2.5), nj.ScenarioError, "network.hidden"),
    ("hidden-negative", lambda: nj.NetworkConfig(hidden=-2), nj.ScenarioError, "network.hidden"),
    ("window-float", lambda: nj.NetworkConfig(window=3.0), nj.ScenarioError, "network.window"),
    ("enabled-text", lambda: nj.NetworkConfig(enabled="no"), nj.ScenarioError, "network.enabled"),
    ("xi-power-float", lambda: nj.CDC2002Plant(xi_power_z1=1.5), ValueError, "xi_power_z1"),
    ("section-type", lambda: nj.Scenario(plant="cdc"), TypeError, "plant"),
    ("run-a-dict", lambda: nj.run({"network": {}}), TypeError, "scenario"),
    ("simulate-config-dict", lambda: nj.simulate(nj.build(_SC), {"t1": 1.0}), TypeError, "config"),
    # values the loader refuses, made in Python: they ran silently
    ("F-negative", lambda: nj.run(_net(F=-1.0)), nj.ScenarioError, "network.F"),
    ("F-nan", lambda: nj.run(_net(F=float("nan"))), nj.ScenarioError, "network.F"),
    ("F-list", lambda: nj.run(_net(F=[10.0, 10.0])), nj.ScenarioError, "network.F"),
    ("F-vector", lambda: nj.run(_net(F=jax.numpy.ones(2))), nj.ScenarioError, "network.F"),
    ("F-text", lambda: nj.run(_net(F="10")), nj.ScenarioError, "network.F"),
    ("slope-0", lambda: nj.run(_net(slope=0.0)), nj.ScenarioError, "network.slope"),
    ("init-seed-float", lambda: nj.run(_net(init_seed=1.5)), nj.ScenarioError,
     "network.init_seed"),
    ("weights-too-many", lambda: nj.run(_net(hidden=10**6)), nj.ScenarioError, "network.hidden"),
    ("speed-1", lambda: nj.run(_sub("observer", speed=1.0)), nj.ScenarioError, "observer.speed"),
    ("noise-std-negative", lambda: nj.run(_sub("disturbance", noise_std=-0.1)),
     nj.ScenarioError, "disturbance.noise_std"),
    ("saturation-negative", lambda: nj.run(_sub("disturbance", saturation=-1.0)),
     nj.ScenarioError, "disturbance.saturation"),
    ("period-0", lambda: nj.run(_sub("command", period=0.0)), nj.ScenarioError, "command.period"),
    ("amplitude-nan", lambda: nj.run(_sub("command", amplitude=float("nan"))), nj.ScenarioError,
     "command.amplitude"),
    ("plant-x0-nan", lambda: nj.run(_R(_SC, plant_x0=np.array([np.nan, 0.0, 0.0]))),
     nj.ScenarioError, "plant_x0"),
    ("lqr-Q-shape", lambda: nj.run(_sub("compensator", lqr_Q=np.eye(2))), nj.ScenarioError,
     "compensator.lqr_Q"),
    ("compensator-A-alone", lambda: nj.run(_sub("compensator", A=np.eye(3))), nj.ScenarioError,
     "compensator"),
    ("fault-coefficient", lambda: nj.run(_sub("fault", coefficient="nope")), nj.ScenarioError,
     "fault.coefficient"),
    ("model-relative-degree", lambda: nj.run(_R(_SC, model=nj.DesignModel(
        F0=[[1.0]], g0=[1.0], h0=[-1.0], a=[-1.0, -2.0], b=1.0))), nj.ScenarioError, "model.a"),
    # since session 24 DesignModel itself refuses it (before: nj.run, keyed model.b)
    ("model-b-0", lambda: nj.run(_R(_SC, model=_R(_SC.model, b=jax.numpy.asarray(0.0)))),
     ValueError, "b"),
    ("design-of-another", lambda: nj.build(_SC, design=nj.design_of(nj.nominal_scenario(_SC))),
     nj.ScenarioError, "design"),
    ("observer-speed-vector", lambda: nj.design(model=_SC.model, controller=_SC.controller,
                                                observer_speed=[3.0, 3.0]), ValueError,
     "observer_speed"),
    # tuning
    ("params-a-string", lambda: nj.resolve_tunables(_SC, "FG"), nj.ScenarioError, "params"),
    ("tunables-names", lambda: nj.Objective(_SC, ["network.F"]), nj.ScenarioError, "tunables"),
    ("tunable-switched-off", lambda: nj.Objective(
        _sub("compensator", enabled=False), tuple(nj.resolve_tunables(_SC, ["lqr_R"])[1])),
     nj.ScenarioError, "compensator.lqr_R"),
    ("Q-not-pd-tuned", lambda: nj.resolve_tunables(_R(_SC, Q=-np.eye(6)), ["Q"]),
     nj.ScenarioError, "Q"),
    ("theta-nan", lambda: nj.gradient(_objective(), {"network.F": np.nan}), ValueError, "theta"),
    ("theta-shape", lambda: nj.value(_objective(), {"network.F": np.ones(2)}), ValueError,
     "theta"),
    ("theta-int", lambda: nj.value(_objective(), {"network.F": 2}), ValueError, "theta"),
    ("apply-theta-list", lambda: nj.apply_theta(_SC, nj.resolve_tunables(_SC, ["F"])[1], [0.0]),
     nj.ScenarioError, "theta"),
    ("min-delta-text", lambda: nj.tune(_objective(), min_delta="0"), nj.ScenarioError,
     "min_delta"),
    ("callback-not-callable", lambda: nj.tune(_objective(), callback=1), nj.ScenarioError,
     "callback"),
    ("tune-nothing", lambda: nj.gradient(nj.Objective(_SC, ()), {}), nj.ScenarioError,
     "tunables"),
    ("tune-a-scenario", lambda: nj.tune(_SC), TypeError, "objective"),
    # sweeps
    ("one-perturbation", lambda: nj.sweep(_SC, _P, 2), nj.ScenarioError, "perturbations"),
    ("n-float", lambda: nj.sweep(_SC, [_P], 2.5), nj.ScenarioError, "n"),
    ("no-devices", lambda: nj.sweep(_SC, [_P], 2, devices=[]), nj.ScenarioError, "devices"),
    ("sweep-bad-base", lambda: nj.sweep(_sub("observer", speed=-1.0), [_P], 2),
     nj.ScenarioError, "observer.speed"),
    ("integer-draw-float", lambda: nj.sweep(
        _SC, [nj.Perturbation("network.init_seed", low=0.5, high=3.7)], 2), nj.ScenarioError,
     "perturbation 'network.init_seed'.low"),
    # session 22: bounds of another shape than the setting (a broadcast error, or a
    # scalar draw written into a vector setting)
    ("draw-bound-misshapen", lambda: nj.sweep(
        dataclasses.replace(_SC, plant_x0=np.zeros(3)),
        [nj.Perturbation("plant_x0", low=np.zeros(2), high=np.ones(2))], 2),
     nj.ScenarioError, "perturbation 'plant_x0'.low"),
    # session 23 (a review): a theta whose setting overflows (reverse mode gave NaN);
    # a field the draw's kind does not read; a fractional grid of a seed
    ("theta-overflows", lambda: nj.gradient(_objective(), {"network.F": 710.0}), ValueError,
     "theta['network.F']"),
    ("normal-with-bounds", lambda: nj.Perturbation("network.F", "normal", std=1.0, high=2.0),
     nj.ScenarioError, "perturbation 'network.F'.high"),
    ("seed-grid-fraction", lambda: nj.sweep(
        _SC, [nj.Perturbation("network.init_seed", "grid", values=[1.5])], 2),
     nj.ScenarioError, "perturbation 'network.init_seed'.values"),
    # session 25 (a review of faults and disturbances): a tuned fault or step that
    # never comes in the horizon had an exact zero gradient; a sweep of one, or of a
    # fault with no coefficient, ran identical runs; a relative draw of an infinite
    # saturation drew NaN for every run, which were counted as diverged
    ("tune-fault-never-comes", lambda: nj.resolve_tunables(
        _sub("fault", coefficient="z1_z1", value=2.0), ["fault.value"]), nj.ScenarioError,
     "fault.value"),
    ("tune-fault-after-horizon", lambda: nj.resolve_tunables(
        _sub("fault", coefficient="z1_z1", value=2.0, time=5.0), ["fault.value"]),
     nj.ScenarioError, "fault.value"),
    ("tune-step-after-horizon", lambda: nj.resolve_tunables(
        _sub("disturbance", input_step=1.0, input_step_time=5.0), ["disturbance.input_step"]),
     nj.ScenarioError, "disturbance.input_step"),
    ("sweep-fault-without-coefficient", lambda: nj.sweep(
        _SC, [nj.Perturbation("fault.value", low=0.0, high=1.0)], 2), nj.ScenarioError,
     "perturbation 'fault.value'"),
    ("sweep-step-never-comes", lambda: nj.sweep(
        _sub("disturbance", input_step=1.0), [nj.Perturbation("disturbance.input_step",
                                                               relative=0.5)], 2),
     nj.ScenarioError, "perturbation 'disturbance.input_step'"),
    ("sweep-relative-of-inf", lambda: nj.sweep(
        _SC, [nj.Perturbation("disturbance.saturation", "normal", relative=0.1)], 2),
     nj.ScenarioError, "perturbation 'disturbance.saturation'"),
    ("sweep-normal-about-inf", lambda: nj.sweep(
        _sub("fault", coefficient="z1_z1"), [nj.Perturbation("fault.time", "normal", std=1.0)],
        2), nj.ScenarioError, "perturbation 'fault.time'"),
    # a fault sets one number: on a matrix coefficient it set every entry
    ("fault-on-a-matrix", lambda: nj.run(_R(_SC, plant=_EXTRA_MODE_PLANT,
                                            fault=nj.FaultConfig("F_extra", -1.0, 0.1))),
     nj.ScenarioError, "fault.coefficient"),
    # nj.Disturbance, which reaches nj.assemble and nj.simulate, checked nothing
    ("disturbance-saturation-negative", lambda: nj.Disturbance(saturation=-0.5), ValueError,
     "saturation"),
    ("disturbance-saturation-0", lambda: nj.Disturbance(saturation=0.0), ValueError,
     "saturation"),
    ("disturbance-noise-negative", lambda: nj.Disturbance(noise_std=-0.05), ValueError,
     "noise_std"),
    ("disturbance-noise-nan", lambda: nj.Disturbance(noise_std=float("nan")), ValueError,
     "noise_std"),
    ("disturbance-fault-time-nan", lambda: nj.Disturbance(fault_time=float("nan")), ValueError,
     "fault_time"),
    ("disturbance-step-inf", lambda: nj.Disturbance(input_step=float("inf")), ValueError,
     "input_step"),
    ("network-hidden-0", lambda: nj.AdaptiveElement(hidden=0), ValueError, "hidden"),
    # a review of the statistics: the held-out rate of n draws was taken over n V runs
    # (a rate of 1.0 with half the runs diverged; a math domain error)
    ("heldout-structural", lambda: nj.evaluate_heldout(_SC, _SC, [nj.Perturbation(
        "observer.variant", "structural", values=["known_input", "printed"])], 2,
        first_index=10, training_indices=()), nj.ScenarioError, "perturbation 'observer.variant'"),
    ("heldout-grid", lambda: nj.evaluate_heldout(_SC, _SC, [nj.Perturbation(
        "command.amplitude", "grid", values=[1.0, 2.0])], 2, first_index=10,
        training_indices=()), nj.ScenarioError, "perturbation 'command.amplitude'"),
    ("fault-plant-misshapen", lambda: _assemble(_R(_SC, plant=_EXTRA_MODE_PLANT), nj.Disturbance(
        fault_plant=eqx.tree_at(lambda p: (p.F_extra, p.g_extra, p.h_extra), _EXTRA_MODE_PLANT,
                                (-np.eye(2), np.ones(2), np.ones(2))))),
     ValueError, "disturbance.fault_plant"),
]  # fmt: skip
