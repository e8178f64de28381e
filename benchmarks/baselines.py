"""Independent implementations of the same closed loop, to check and to time nmp_jax.

Every baseline here simulates the loop of the README "Semantics" section with its own
code; from the library it takes only the *designed numbers* (``Abar``, the observer gain
``K``, ``P``, the compensator, the initial weights) of a built :class:`nmp_jax.ClosedLoop`,
collected once in :class:`LoopData`. The semantics they share:

- at ``t_k = k Ts`` the sampler pushes ``(u(t_k^-), y(t_k))`` into a ring buffer (zero
  history) and assembles ``eta_k = [1, u(t_k^-), u(t_k - d), ..., y(t_k), ...]`` (15),
  held over ``[t_k, t_k+1)``; ``u(0^-) = 0``;
- within an interval the plant, controller, reference model, observer, compensator and
  the weights ``M``, ``N`` move continuously; ``yc(t)`` is evaluated at the solver's
  stage times; ``u = u_ec - u_NN - u_dc``;
- ``u(t_k+1^-)`` is the control at the end of the interval with the old ``eta_k``.

The baselines:

1. :func:`numpy_rk4` -- a plain NumPy loop, classical RK4 at ``Ts / substeps``.
2. :func:`solve_ivp_loop` -- ``scipy.integrate.solve_ivp`` restarted on every interval.
3. :func:`python_control_nominal` -- python-control's ``input_output_response`` on the
   nominal loop only (plant (27) + controller (30) + reference model). See
   :data:`PYTHON_CONTROL_CANNOT_EXPRESS`.
4. :class:`ScanLoop` -- a hand-written ``jax.lax.scan`` RK4 on flat arrays, no
   equinox / diffrax: the overhead-free bound for the library's path.

Only the example's plant structure is supported (:class:`nmp_jax.CDC2002Plant`, relative
degree 1, no disturbance or fault); :meth:`LoopData.from_loop` refuses anything else.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

#: What python-control's ``input_output_response`` cannot express of this loop.
PYTHON_CONTROL_CANNOT_EXPRESS = (
    "the sampled ring buffer: eta_k is assembled at the sample instants t_k = k Ts from "
    "u(t_k^-) and delayed samples and held over each interval (a hybrid "
    "continuous/discrete state); input_output_response integrates one continuous-time "
    "(or one discrete-time) interconnection, so the network (15)-(16), its adaptive laws "
    "(22) fed by eta_k, and with them the observer-driven adaptation are left out. Only "
    "the nominal loop (plant (27) + controller (30) + reference model) is simulated."
)

_PLANT_COEFFS = (
    "xi_xi", "xi_z1", "xi_z2", "xi_u", "z1_z1", "z1_z1z2sq", "z1_xi", "z2_z2", "z2_z1", "z2_xi",
)  # fmt: skip


def _f(x: Any) -> float:
    return float(np.asarray(x))


def _a(x: Any) -> np.ndarray:
    return np.array(np.asarray(x), dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class LoopData:
    """The numbers of one built loop, as float64 NumPy arrays, and its sizes.

    The flat state is ``[plant (3), xc (nc), x_l (nl), E_hat (ne), x_dc (nd), M (n2 + 1),
    N (n_eta * n2, row-major)]``.
    """

    Ts: float
    delay_steps: int
    window: int
    relative_degree: int
    hidden: int
    command_kind: str
    amplitude: float
    period: float
    plant: dict[str, float]
    xi_power_z1: int
    xi_power_z2: int
    Ac: np.ndarray
    bc: np.ndarray
    cc: np.ndarray
    dc: float
    Abar: np.ndarray
    br: np.ndarray
    cy: np.ndarray
    obs_A: np.ndarray
    obs_C: np.ndarray
    obs_K: np.ndarray
    obs_bbar: np.ndarray
    known_input: bool
    Pb: np.ndarray
    A_dc: np.ndarray
    B_dc: np.ndarray
    c_dc: np.ndarray
    d_dc: np.ndarray
    network_enabled: bool
    bias: float
    slope: float
    F: float
    G: float
    k: float
    M0: np.ndarray
    N0: np.ndarray
    plant_x0: np.ndarray
    divergence_bound: float = 1e6

    @classmethod
    def from_loop(cls, loop: Any, divergence_bound: float = 1e6) -> LoopData:
        """Collect the numbers of a :class:`nmp_jax.ClosedLoop` (the example's structure)."""
        import nmp_jax as nj

        if type(loop.plant) is not nj.CDC2002Plant:
            raise NotImplementedError("the baselines implement the example plant (27) only")
        if loop.model.relative_degree != 1:
            raise NotImplementedError("the baselines implement relative degree 1 only")
        dist = loop.disturbance
        quiet = (
            dist.noise_std is None
            and dist.fault_plant is None
            and _f(dist.input_constant) == 0.0
            and (_f(dist.input_step) == 0.0 or math.isinf(_f(dist.input_step_time)))
            and math.isinf(_f(dist.saturation))
        )
        if not quiet:
            raise NotImplementedError("the baselines implement the undisturbed loop only")
        comp = loop.compensator
        nz = 1 + loop.controller.order
        return cls(
            Ts=float(loop.sample_period),
            delay_steps=int(loop.delay_steps),
            window=int(loop.window),
            relative_degree=1,
            hidden=int(loop.network.hidden),
            command_kind=loop.command.kind,
            amplitude=_f(loop.command.amplitude),
            period=_f(loop.command.period),
            plant={c: _f(getattr(loop.plant, c)) for c in _PLANT_COEFFS},
            xi_power_z1=int(loop.plant.xi_power_z1),
            xi_power_z2=int(loop.plant.xi_power_z2),
            Ac=_a(loop.controller.Ac),
            bc=_a(loop.controller.bc),
            cc=_a(loop.controller.cc),
            dc=_f(loop.controller.dc),
            Abar=_a(loop.reference.Abar),
            br=_a(loop.reference.br),
            cy=_a(loop.reference.cy),
            obs_A=_a(loop.observer.A),
            obs_C=_a(loop.observer.C),
            obs_K=_a(loop.observer.K),
            obs_bbar=_a(loop.observer.bbar),
            known_input=loop.observer.variant == "known_input",
            Pb=_a(loop.P) @ _a(loop.observer.bbar),
            A_dc=np.zeros((0, 0)) if comp is None else _a(comp.A_dc),
            B_dc=np.zeros((0, nz)) if comp is None else _a(comp.B_dc),
            c_dc=np.zeros(0) if comp is None else _a(comp.c_dc),
            d_dc=np.zeros(nz) if comp is None else _a(comp.d_dc),
            network_enabled=bool(loop.network_enabled),
            bias=_f(loop.network.bias),
            slope=_f(loop.network.slope),
            F=_f(loop.network.F),
            G=_f(loop.network.G),
            k=_f(loop.network.k),
            M0=_a(loop.M0),
            N0=_a(loop.N0),
            plant_x0=_a(loop.plant_x0),
            divergence_bound=float(divergence_bound),
        )

    # -- sizes ---------------------------------------------------------------------
    @property
    def nc(self) -> int:
        return self.Ac.shape[0]

    @property
    def nl(self) -> int:
        return self.Abar.shape[0]

    @property
    def ne(self) -> int:
        return self.obs_A.shape[0]

    @property
    def nd(self) -> int:
        return self.A_dc.shape[0]

    @property
    def n_eta(self) -> int:
        return 1 + (self.window - self.relative_degree) + self.window

    @property
    def buffer_length(self) -> int:
        return (self.window - 1) * self.delay_steps + 1

    @property
    def sizes(self) -> tuple[int, ...]:
        """Lengths of the state blocks, in the flat layout's order."""
        return (3, self.nc, self.nl, self.ne, self.nd, self.hidden + 1, self.n_eta * self.hidden)

    @property
    def n_state(self) -> int:
        return sum(self.sizes)

    def offsets(self) -> list[int]:
        return list(np.cumsum((0,) + self.sizes))

    def initial_state(self) -> np.ndarray:
        """The flat initial state (zero except the plant's ``x0`` and the weights)."""
        x = np.zeros(self.n_state)
        o = self.offsets()
        x[o[0] : o[1]] = self.plant_x0
        x[o[5] : o[6]] = self.M0
        x[o[6] : o[7]] = self.N0.reshape(-1)
        return x

    def command(self, t: float, left: bool = False) -> float:
        """``yc(t)`` with the library's definition (README "Semantics"): right-continuous,
        or its left limit ``yc(t^-)`` (a stage at a step's end), a switch within a
        rounding error of ``t`` counting as at ``t``."""
        A = self.amplitude
        tol = 16 * np.finfo(float).eps * max(1.0, abs(t))
        ts = t - tol if left else t + tol  # the time just inside the side asked for
        if self.command_kind == "step":
            return A if ts >= 0 else 0.0
        if self.command_kind == "square":
            return A if ts % self.period < 0.5 * self.period else -A
        return A * math.sin(2 * math.pi * t / self.period)


class BaselineRun(NamedTuple):
    """What a baseline returns: signals at the sample instants ``k = 0 .. K`` (just
    after the sample update, as :class:`nmp_jax.Result`), the final weights, and the
    running sums of :class:`nmp_jax.RunningMetrics` (``sum_e2``, ``max_abs_e``)."""

    t: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u: np.ndarray
    u_nn: np.ndarray
    M_final: np.ndarray
    N_final: np.ndarray
    sum_e2: float
    max_abs_e: float


# ======================================================================================
# 1. NumPy, by hand
# ======================================================================================


class NumpyLoop:
    """The loop's right-hand side and signals in plain NumPy (one run, float64).

    Written the way a researcher would: unpack the flat state, compute the signals,
    return the rates. ``eta`` is the held network input of the current interval.
    """

    def __init__(self, d: LoopData):
        self.d = d
        o = d.offsets()
        self.sl = [slice(o[i], o[i + 1]) for i in range(7)]
        p = d.plant
        self.p = p
        self.n_eta, self.n2 = d.n_eta, d.hidden

    def signals(self, t: float, x: np.ndarray, eta: np.ndarray, left: bool = False) -> tuple:
        """``(yc, y, y_ref, e, u, u_nn, u_dc, z, z_obs, sigma, s, v)`` at ``t`` (``left``:
        with the command's left limit)."""
        d = self.d
        sp, sc, sl, se, sd, sm, sn = self.sl
        xp, xc, xl, xdc = x[sp], x[sc], x[sl], x[sd]
        yc = d.command(t, left)
        y = xp[0]
        y_ref = d.cy @ xl
        e = yc - y
        u_ec = d.cc @ xc + d.dc * e
        z = np.concatenate(([y_ref - y], xl[-d.nc :] - xc))
        if d.network_enabled:
            N = x[sn].reshape(self.n_eta, self.n2)
            v = N.T @ eta
            s = 1.0 / (1.0 + np.exp(-d.slope * v))
            sigma = np.concatenate(([d.bias], s))
            u_nn = x[sm] @ sigma
        else:
            v = s = sigma = None
            u_nn = 0.0
        if d.nd:
            u_dc = d.c_dc @ xdc + d.d_dc @ z
            z_obs = np.concatenate((z, xdc))
        else:
            u_dc, z_obs = 0.0, z
        u = u_ec - u_nn - u_dc
        return yc, y, y_ref, e, u, u_nn, u_dc, z, z_obs, sigma, s, v

    def rhs(self, t: float, x: np.ndarray, eta: np.ndarray, left: bool = False) -> np.ndarray:
        """The time derivative of the flat state, ``eta`` held."""
        d, p = self.d, self.p
        sp, sc, sl, se, sd, sm, sn = self.sl
        yc, y, _, e, u, u_nn, _, z, z_obs, sigma, s, v = self.signals(t, x, eta, left)
        xi, z1, z2 = x[sp]
        xc, xl, E_hat, xdc = x[sc], x[sl], x[se], x[sd]
        out = np.empty_like(x)
        out[0] = p["xi_xi"] * xi + p["xi_z1"] * z1 + p["xi_z2"] * z2 + p["xi_u"] * u
        out[1] = p["z1_z1"] * z1 + p["z1_z1z2sq"] * z1 * z2**2 + p["z1_xi"] * xi**d.xi_power_z1
        out[2] = p["z2_z2"] * z2 + p["z2_z1"] * z1 + p["z2_xi"] * xi**d.xi_power_z2
        out[sc] = d.Ac @ xc + d.bc * e
        out[sl] = d.Abar @ xl + d.br * yc
        rate = d.obs_A @ E_hat + d.obs_K @ (z_obs - d.obs_C @ E_hat)
        if d.known_input:
            rate = rate + d.obs_bbar * u_nn
        out[se] = rate
        out[sd] = d.A_dc @ xdc + d.B_dc @ z
        if d.network_enabled:
            M, N = x[sm], x[sn].reshape(self.n_eta, self.n2)
            r = E_hat @ d.Pb
            ds = d.slope * s * (1.0 - s)
            sigma_prime_v = np.concatenate(([0.0], ds * v))
            out[sm] = -d.F * ((sigma - sigma_prime_v) * r + d.k * M)
            out[sn] = (-d.G * (r * np.outer(eta, M[1:] * ds) + d.k * N)).reshape(-1)
        else:
            out[sm] = 0.0
            out[sn] = 0.0
        return out


def _eta(d: LoopData, buf: np.ndarray, head: int) -> np.ndarray:
    """(15) from the ring buffer ``buf`` (``(L, 2)``: ``u``, ``y``) whose newest slot is ``head``."""
    L, D, n1, r = d.buffer_length, d.delay_steps, d.window, d.relative_degree
    u_taps = [buf[(head - D * j) % L, 0] for j in range(n1 - r)]
    y_taps = [buf[(head - D * j) % L, 1] for j in range(n1)]
    return np.array([1.0, *u_taps, *y_taps])


def _rk4_step(f: Callable, t0: float, dt: float, x: np.ndarray, eta: np.ndarray) -> np.ndarray:
    k1 = f(t0, x, eta)
    k2 = f(t0 + 0.5 * dt, x + dt * (0.5 * k1), eta)
    k3 = f(t0 + 0.5 * dt, x + dt * (0.5 * k2), eta)
    k4 = f(t0 + dt, x + dt * k3, eta, True)  # the step's end: the inputs' left limits
    return x + dt * (k1 / 6 + k2 / 3 + k3 / 3 + k4 / 6)


def _sampled_loop(d: LoopData, t1: float, advance: Callable, record: bool) -> BaselineRun:
    """The sample-and-hold loop shared by the NumPy baselines; ``advance(t0, x, eta)``
    integrates one interval."""
    K = round(t1 / d.Ts)
    Ts = d.Ts
    lp = NumpyLoop(d)
    x = d.initial_state()
    L = d.buffer_length
    buf = np.zeros((L, 2))
    head = -1
    u_before = 0.0
    n = K + 1 if record else 1
    ys, yrefs, us, unns = (np.full(n, np.nan) for _ in range(4))
    sum_e2, max_abs_e = 0.0, 0.0
    alive = True
    for k in range(K + 1):
        t = k * Ts
        # sample update at t_k: push (u(t_k^-), y(t_k)), assemble eta_k
        head = (head + 1) % L
        buf[head] = (u_before, x[0])
        eta = _eta(d, buf, head)
        _, y, y_ref, _, u, u_nn, *_ = lp.signals(t, x, eta)
        e = y_ref - y
        sum_e2 += e * e
        max_abs_e = max(max_abs_e, abs(e))
        if record or k == K:
            i = k if record else 0
            ys[i], yrefs[i], us[i], unns[i] = y, y_ref, u, u_nn
        if k == K:
            break
        x_new = advance(t, x, eta)
        if not np.max(np.abs(x_new)) <= d.divergence_bound:
            alive = False
            break
        x = x_new
        u_before = lp.signals(t + Ts, x, eta, True)[4]  # u(t_{k+1}^-)
    if not alive:
        raise FloatingPointError(f"baseline diverged at t = {(k + 1) * Ts}")
    o = d.offsets()
    return BaselineRun(
        t=np.arange(n) * Ts if record else np.array([K * Ts]),
        y=ys, y_ref=yrefs, u=us, u_nn=unns,
        M_final=x[o[5] : o[6]].copy(),
        N_final=x[o[6] : o[7]].reshape(d.n_eta, d.hidden).copy(),
        sum_e2=sum_e2, max_abs_e=max_abs_e,
    )  # fmt: skip


def numpy_rk4(d: LoopData, t1: float, *, substeps: int = 1, record: bool = True) -> BaselineRun:
    """Baseline 1: a plain NumPy loop, classical RK4 at ``Ts / substeps``, float64."""
    rhs = NumpyLoop(d).rhs
    dt = d.Ts / substeps

    def advance(t0: float, x: np.ndarray, eta: np.ndarray) -> np.ndarray:
        for j in range(substeps):
            x = _rk4_step(rhs, t0 + j * dt, dt, x, eta)
        return x

    return _sampled_loop(d, t1, advance, record)


# ======================================================================================
# 2. scipy.integrate.solve_ivp, restarted on every sample interval
# ======================================================================================


def solve_ivp_loop(
    d: LoopData,
    t1: float,
    *,
    method: str = "RK45",
    rtol: float = 1e-9,
    atol: float = 1e-11,
    record: bool = True,
) -> BaselineRun:
    """Baseline 2: ``scipy.integrate.solve_ivp`` restarted over each sample interval
    (the held ``eta_k`` makes the right-hand side change at every ``t_k``)."""
    import scipy.integrate

    rhs = NumpyLoop(d).rhs

    def advance(t0: float, x: np.ndarray, eta: np.ndarray) -> np.ndarray:
        sol = scipy.integrate.solve_ivp(
            rhs, (t0, t0 + d.Ts), x, method=method, rtol=rtol, atol=atol, args=(eta,)
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {t0}: {sol.message}")
        return sol.y[:, -1]

    return _sampled_loop(d, t1, advance, record)


# ======================================================================================
# 3. python-control: the nominal loop only
# ======================================================================================


def python_control_system(scenario: Any) -> Any:
    """The nominal loop of ``scenario`` as a python-control interconnection.

    Plant (27) as a ``NonlinearIOSystem``; the controller (30) and the design model (28)
    as ``StateSpace`` systems; the reference model (4) is the design model under a copy
    of the controller (an interconnection, not a hand-assembled ``Abar``); the command
    ``yc(t)`` is a static time-varying system, so it is evaluated at the solver's stage
    times (``input_output_response`` would interpolate a sampled input linearly, which
    smears the square wave's jumps). Output: ``[y, y_ref, u]``.
    """
    import control as ct

    sc = scenario
    p = {c: _f(getattr(sc.plant, c)) for c in _PLANT_COEFFS}
    pw1, pw2 = int(sc.plant.xi_power_z1), int(sc.plant.xi_power_z2)

    def plant_rhs(t, x, u, params):
        xi, z1, z2 = x
        return [
            p["xi_xi"] * xi + p["xi_z1"] * z1 + p["xi_z2"] * z2 + p["xi_u"] * u[0],
            p["z1_z1"] * z1 + p["z1_z1z2sq"] * z1 * z2**2 + p["z1_xi"] * xi**pw1,
            p["z2_z2"] * z2 + p["z2_z1"] * z1 + p["z2_xi"] * xi**pw2,
        ]

    plant = ct.nlsys(
        plant_rhs, lambda t, x, u, params: x[:1], inputs=["u"], outputs=["y"], states=3,
        name="plant",
    )  # fmt: skip
    ctrl = sc.controller
    C = dict(A=_a(ctrl.Ac), B=_a(ctrl.bc)[:, None], C=_a(ctrl.cc)[None, :], D=[[_f(ctrl.dc)]])
    controller = ct.ss(
        C["A"], C["B"], C["C"], C["D"], inputs=["e"], outputs=["u"], name="controller"
    )
    m = sc.model
    if m.relative_degree != 1:
        raise NotImplementedError("relative degree 1 only")
    q = m.F0.shape[0]
    Am = np.block([[np.array([[_f(m.a[0])]]), _a(m.h0)[None, :]], [_a(m.g0)[:, None], _a(m.F0)]])
    Bm = np.concatenate([[_f(m.b)], np.zeros(q)])[:, None]
    Cm = np.concatenate([[1.0], np.zeros(q)])[None, :]
    model = ct.ss(Am, Bm, Cm, 0.0, inputs=["u_l"], outputs=["y_ref"], name="design_model")
    ref_ctrl = ct.ss(
        C["A"], C["B"], C["C"], C["D"], inputs=["e_l"], outputs=["u_l"], name="ref_controller"
    )
    kind, A, period = sc.command.kind, _f(sc.command.amplitude), _f(sc.command.period)

    def yc(t, x, u, params):
        if kind == "step":
            return [A if t >= 0 else 0.0]
        if kind == "square":
            return [A if t % period < 0.5 * period else -A]
        return [A * math.sin(2 * math.pi * t / period)]

    command = ct.nlsys(None, yc, inputs=0, outputs=["yc"], name="command")
    e = ct.summing_junction(inputs=["yc", "-y"], output="e", name="error")
    e_l = ct.summing_junction(inputs=["yc", "-y_ref"], output="e_l", name="ref_error")
    return ct.interconnect(
        [plant, controller, model, ref_ctrl, command, e, e_l],
        inplist=[], outlist=["y", "y_ref", "u"], name="nominal_loop",
    )  # fmt: skip


def python_control_nominal(
    scenario: Any, t1: float, *, rtol: float = 1e-9, atol: float = 1e-11, system: Any = None
) -> dict[str, np.ndarray]:
    """Baseline 3: ``control.input_output_response`` of the nominal loop over
    ``[0, t1]``, RK45 at ``rtol``/``atol``, reported at the sample instants."""
    import control as ct

    sys = python_control_system(scenario) if system is None else system
    Ts = float(scenario.sample_period)
    K = round(t1 / Ts)
    T = np.arange(K + 1) * Ts
    x0 = np.zeros(sys.nstates)
    if scenario.plant_x0 is not None:
        x0[:3] = _a(scenario.plant_x0)  # the plant's states come first
    resp = ct.input_output_response(
        sys, T, 0.0, x0, solve_ivp_method="RK45", solve_ivp_kwargs=dict(rtol=rtol, atol=atol)
    )
    y, y_ref, u = resp.outputs
    return dict(t=resp.time, y=y, y_ref=y_ref, u=u)


# ======================================================================================
# 4. A hand-written jax.lax.scan RK4 on flat arrays
# ======================================================================================


class ScanParams(NamedTuple):
    """The loop's numbers as JAX arrays: the arguments of the compiled scan (not baked
    in as constants, as the library's arrays are not)."""

    plant: Any  # (10,) plant coefficients in the order of _PLANT_COEFFS
    Ac: Any
    bc: Any
    cc: Any
    dc: Any
    Abar: Any
    br: Any
    cy: Any
    obs_A: Any
    obs_C: Any
    obs_K: Any
    obs_bbar: Any
    Pb: Any
    A_dc: Any
    B_dc: Any
    c_dc: Any
    d_dc: Any
    net: Any  # (5,): bias, slope, F, G, k
    amplitude: Any
    period: Any
    x0: Any  # flat initial state


def scan_params(d: LoopData, dtype: Any) -> ScanParams:
    """:class:`ScanParams` of ``d`` in ``dtype`` (``jnp.float64`` needs ``jax_enable_x64``)."""
    import jax.numpy as jnp

    a = lambda v: jnp.asarray(v, dtype)
    return ScanParams(
        plant=a([d.plant[c] for c in _PLANT_COEFFS]),
        Ac=a(d.Ac), bc=a(d.bc), cc=a(d.cc), dc=a(d.dc), Abar=a(d.Abar), br=a(d.br), cy=a(d.cy),
        obs_A=a(d.obs_A), obs_C=a(d.obs_C), obs_K=a(d.obs_K), obs_bbar=a(d.obs_bbar), Pb=a(d.Pb),
        A_dc=a(d.A_dc), B_dc=a(d.B_dc), c_dc=a(d.c_dc), d_dc=a(d.d_dc),
        net=a([d.bias, d.slope, d.F, d.G, d.k]), amplitude=a(d.amplitude), period=a(d.period),
        x0=a(d.initial_state()),
    )  # fmt: skip


#: how :class:`ScanLoop` writes its small matrix-vector products
MATVECS = ("dot", "unrolled")


class ScanLoop:
    """Baseline 4: a hand-written ``jax.lax.scan`` RK4 of the full loop on flat arrays.

    A plain ``lax.scan`` over the sample intervals; in each, the sample update (ring
    buffer write, ``eta_k`` gather) and ``substeps`` RK4 steps with the stages written
    out, and the same per-interval bookkeeping as the library (running metrics,
    divergence check, freezing a dead run). No equinox, no diffrax, no pytrees of
    modules: one flat state vector, the numbers passed in as :class:`ScanParams`.

    Batch axes are *trailing*: the state is ``(n_state, *batch)`` and a batched number
    of :class:`ScanParams` (``amplitude``, a column of ``plant``) has shape ``batch``
    (``plant``: ``(10, *batch)``). With ``batch = ()`` this is one run, which can also be
    ``jax.vmap``-ed (then XLA sees the batch as the *leading* axis, as in the library's
    ``vmap`` path); :meth:`batched` runs a batch in the trailing (structure-of-arrays)
    layout without ``vmap``.

    ``loop(params)`` simulates ``[0, t1]``. With ``record`` the result holds
    ``y, y_ref, u, u_nn`` at every sample; otherwise only the final state, status and
    metrics.
    """

    def __init__(
        self, d: LoopData, t1: float, *, substeps: int = 1, record: bool = True, matvec: str = "dot"
    ):
        if matvec not in MATVECS:
            raise ValueError(f"`matvec` must be one of {MATVECS}, got {matvec!r}")
        self.matvec = matvec
        self.d = d
        self.K = round(t1 / d.Ts)
        self.Ts = d.Ts
        self.dt = d.Ts / substeps
        self.substeps = substeps
        self.record = record
        self.o = d.offsets()
        self.u_idx = np.arange(d.window - d.relative_degree) * d.delay_steps
        self.y_idx = np.arange(d.window) * d.delay_steps

    # -- helpers -------------------------------------------------------------------
    def mv(self, A: Any, x: Any) -> Any:
        """``A @ x`` for a small ``A`` (``(m, n)`` or ``(n,)``) and ``x`` of shape
        ``(n, *batch)``: a ``dot`` (``matvec="dot"``), or written out entry by entry as
        scalar multiply-adds (``"unrolled"``), which leaves XLA only elementwise work."""
        import jax.numpy as jnp

        if self.matvec == "dot":
            return jnp.tensordot(A, x, axes=1)
        n = x.shape[0]
        if A.ndim == 1:
            return sum(A[j] * x[j] for j in range(n))
        return jnp.stack([sum(A[i, j] * x[j] for j in range(n)) for i in range(A.shape[0])])

    @staticmethod
    def col(v: Any, like: Any) -> Any:
        """A parameter vector ``(n,)`` shaped to broadcast against ``(n, *batch)``."""
        return v.reshape(v.shape + (1,) * (like.ndim - 1))

    # -- the continuous part -------------------------------------------------------
    def command(self, p: ScanParams, t: Any, left: bool = False) -> Any:
        import jax.numpy as jnp

        A, kind = p.amplitude, self.d.command_kind
        tol = 16 * jnp.finfo(jnp.result_type(t)).eps * jnp.maximum(1.0, jnp.abs(t))
        ts = t - tol if left else t + tol  # as NumpyLoop's: the side asked for
        if kind == "step":
            return jnp.where(ts >= 0, A, 0.0 * A)
        if kind == "square":
            return jnp.where(jnp.mod(ts, p.period) < 0.5 * p.period, A, -A)
        return A * jnp.sin(2 * jnp.pi * t / p.period)

    def signals(self, p: ScanParams, t: Any, x: Any, eta: Any, left: bool = False) -> tuple:
        """``(yc, y, y_ref, e, u, u_nn, z, z_obs, sigma, s, v)`` at ``t``."""
        import jax
        import jax.numpy as jnp

        d, o, mv = self.d, self.o, self.mv
        batch = x.shape[1:]
        xc, xl, xdc = x[o[1] : o[2]], x[o[2] : o[3]], x[o[4] : o[5]]
        yc = self.command(p, t, left)
        y = x[0]
        y_ref = mv(p.cy, xl)
        e = yc - y
        u_ec = mv(p.cc, xc) + p.dc * e
        z = jnp.concatenate([(y_ref - y)[None], xl[-d.nc :] - xc])
        if d.network_enabled:
            N = x[o[6] : o[7]].reshape((d.n_eta, d.hidden) + batch)
            if self.matvec == "dot":
                v = jnp.einsum("ij...,i...->j...", N, eta)
            else:
                v = jnp.stack(
                    [sum(N[i, j] * eta[i] for i in range(d.n_eta)) for j in range(d.hidden)]
                )
            s = jax.nn.sigmoid(p.net[1] * v)
            sigma = jnp.concatenate([jnp.broadcast_to(p.net[0], (1,) + batch), s])
            u_nn = sum(x[o[5] + i] * sigma[i] for i in range(d.hidden + 1))
        else:
            v = s = sigma = None
            u_nn = 0.0 * y
        if d.nd:
            u_dc = mv(p.c_dc, xdc) + mv(p.d_dc, z)
            z_obs = jnp.concatenate([z, xdc])
        else:
            u_dc, z_obs = 0.0 * y, z
        u = u_ec - u_nn - u_dc
        return yc, y, y_ref, e, u, u_nn, z, z_obs, sigma, s, v

    def rhs(self, p: ScanParams, t: Any, x: Any, eta: Any, left: bool = False) -> Any:
        """The time derivative of the flat state, ``eta`` held."""
        import jax.numpy as jnp

        d, o, mv, col = self.d, self.o, self.mv, self.col
        yc, _, _, e, u, u_nn, z, z_obs, sigma, s, v = self.signals(p, t, x, eta, left)
        c = p.plant
        xi, z1, z2 = x[0], x[1], x[2]
        xc, xl, E_hat, xdc = x[o[1] : o[2]], x[o[2] : o[3]], x[o[3] : o[4]], x[o[4] : o[5]]
        plant = jnp.stack([
            c[0] * xi + c[1] * z1 + c[2] * z2 + c[3] * u,
            c[4] * z1 + c[5] * z1 * z2**2 + c[6] * xi**d.xi_power_z1,
            c[7] * z2 + c[8] * z1 + c[9] * xi**d.xi_power_z2,
        ])  # fmt: skip
        rate = mv(p.obs_A, E_hat) + mv(p.obs_K, z_obs - mv(p.obs_C, E_hat))
        if d.known_input:
            rate = rate + col(p.obs_bbar, x) * u_nn
        parts = [
            plant, mv(p.Ac, xc) + col(p.bc, x) * e, mv(p.Abar, xl) + col(p.br, x) * yc, rate,
            mv(p.A_dc, xdc) + mv(p.B_dc, z),
        ]  # fmt: skip
        if d.network_enabled:
            M, N = x[o[5] : o[6]], x[o[6] : o[7]].reshape((d.n_eta, d.hidden) + x.shape[1:])
            F, G, k = p.net[2], p.net[3], p.net[4]
            r = mv(p.Pb, E_hat)
            ds = p.net[1] * s * (1.0 - s)
            sigma_prime_v = jnp.concatenate([jnp.zeros_like(ds[:1]), ds * v])
            parts.append(-F * ((sigma - sigma_prime_v) * r + k * M))
            N_dot = -G * (r * (eta[:, None] * (M[1:] * ds)[None]) + k * N)
            parts.append(N_dot.reshape((-1,) + x.shape[1:]))
        else:
            parts.append(jnp.zeros_like(x[o[5] :]))
        return jnp.concatenate(parts)

    def rk4(self, p: ScanParams, t0: Any, x: Any, eta: Any) -> Any:
        """``substeps`` classical RK4 steps over ``[t0, t0 + Ts]``."""
        dt = self.dt
        for j in range(self.substeps):
            ta = t0 + j * dt
            k1 = self.rhs(p, ta, x, eta)
            k2 = self.rhs(p, ta + 0.5 * dt, x + dt * (0.5 * k1), eta)
            k3 = self.rhs(p, ta + 0.5 * dt, x + dt * (0.5 * k2), eta)
            k4 = self.rhs(p, ta + dt, x + dt * k3, eta, True)  # the left limits
            x = x + dt * (k1 / 6 + k2 / 3 + k3 / 3 + k4 / 6)
        return x

    # -- the discrete part ---------------------------------------------------------
    def observe(
        self, p: ScanParams, k: Any, x: Any, buf: Any, u_before: Any, alive: Any, metrics: tuple
    ):
        """The sample update at ``t_k`` and the metrics; ``(t, buf, eta, rec, metrics)``."""
        import jax
        import jax.numpy as jnp

        L = self.d.buffer_length
        dtype = x.dtype
        t = k.astype(dtype) * self.Ts
        head = k % L  # all runs sample together: the head is never batched
        sample = jnp.stack([u_before, x[0]])[None]
        buf = jax.lax.dynamic_update_slice(buf, sample, (head,) + (0,) * (buf.ndim - 1))
        ones = jnp.ones((1,) + x.shape[1:], dtype)
        eta = jnp.concatenate(
            [ones, buf[(head - self.u_idx) % L, 0], buf[(head - self.y_idx) % L, 1]]
        )
        _, y, y_ref, _, u, u_nn, *_ = self.signals(p, t, x, eta)
        e = jnp.where(alive, jnp.abs(y_ref - y), 0.0)
        w = alive.astype(dtype)
        cnt, se2, stae, su2, me, mu, munn = metrics
        metrics = (
            cnt + alive.astype(jnp.int32), se2 + w * e**2, stae + w * t * e,
            su2 + w * jnp.where(alive, u, 0.0) ** 2, jnp.maximum(me, e),
            jnp.maximum(mu, jnp.where(alive, jnp.abs(u), 0.0)),
            jnp.maximum(munn, jnp.where(alive, jnp.abs(u_nn), 0.0)),
        )  # fmt: skip
        return t, buf, eta, (y, y_ref, u, u_nn), metrics

    def interval(self, p: ScanParams, carry: tuple, k: Any) -> tuple:
        """One simulated step: sample update, RK4 over the interval, divergence check."""
        import jax.numpy as jnp

        x, buf, u_before, alive, t_div, metrics = carry
        t, buf, eta, rec, metrics = self.observe(p, k, x, buf, u_before, alive, metrics)
        x_new = self.rk4(p, t, jnp.where(alive, x, p.x0), eta)
        keep = alive & (jnp.max(jnp.abs(x_new), axis=0) <= self.d.divergence_bound)
        t_div = jnp.where(alive & ~keep, t + self.Ts, t_div)
        x = jnp.where(keep, x_new, x)
        u_end = self.signals(p, t + self.Ts, x, eta, True)[4]  # u(t_{k+1}^-)
        u_before = jnp.where(keep, u_end, 0.0 * u_before)
        rec = tuple(jnp.where(alive, a, jnp.nan) for a in rec) if self.record else None
        return (x, buf, u_before, keep, t_div, metrics), rec

    def initial_carry(self, p: ScanParams) -> tuple:
        import jax.numpy as jnp

        x0 = p.x0
        batch, dtype = x0.shape[1:], x0.dtype
        zero = jnp.zeros(batch, dtype)
        metrics0 = (jnp.zeros(batch, jnp.int32),) + (zero,) * 6
        buf = jnp.zeros((self.d.buffer_length, 2) + batch, dtype)
        return (x0, buf, zero, jnp.ones(batch, bool), jnp.full(batch, jnp.inf, dtype), metrics0)

    def __call__(self, p: ScanParams) -> dict[str, Any]:
        """Simulate ``[0, t1]``; ``p.x0`` has shape ``(n_state, *batch)``."""
        import jax
        import jax.numpy as jnp

        d, o = self.d, self.o
        carry, recs = jax.lax.scan(
            lambda c, k: self.interval(p, c, k), self.initial_carry(p), jnp.arange(self.K)
        )
        x, buf, u_before, alive, t_div, metrics = carry
        _, _, _, last, metrics = self.observe(
            p, jnp.asarray(self.K), x, buf, u_before, alive, metrics
        )
        batch = x.shape[1:]
        out = dict(
            x_final=x, alive=alive, t_diverged=t_div, sum_e2=metrics[1], max_abs_e=metrics[4],
            M_final=x[o[5] : o[6]], N_final=x[o[6] : o[7]].reshape((d.n_eta, d.hidden) + batch),
        )  # fmt: skip
        if self.record:
            last = tuple(jnp.where(alive, a, jnp.nan) for a in last)
            for name, a, b in zip(("y", "y_ref", "u", "u_nn"), recs, last, strict=True):
                out[name] = jnp.concatenate([a, b[None]])
        return out

    def batched(self, p: ScanParams, amplitude: Any, z1_z1: Any) -> dict[str, Any]:
        """A batch in the trailing layout: runs differ in the command amplitude and the
        plant coefficient ``z1_z1`` (shape ``(B,)`` each); everything else is shared."""
        import jax.numpy as jnp

        B = amplitude.shape[0]
        plant = jnp.broadcast_to(p.plant[:, None], (10, B)).at[4].set(z1_z1)
        x0 = jnp.broadcast_to(p.x0[:, None], (p.x0.shape[0], B))
        return self(p._replace(plant=plant, amplitude=amplitude, x0=x0))
