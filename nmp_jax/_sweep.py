"""Monte Carlo robustness sweeps: perturbed scenarios, each run with the NN and, paired on
the same draw, with the nominal (linear) controller alone.

Runs are drawn by run index (``fold_in(key, index)``), so the results do not depend on
the chunk size, the number of devices, or on a resume. Each chunk is one ``vmap`` of
the paired simulation, sharded over all JAX devices, and returns per-run metrics only
(and, on request, down-sampled traces); so memory is bounded in ``n``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._closed_loop import Design
from ._fields import finite_or_none, one_line, require_instance, strongly_typed
from ._metrics import run_metrics
from ._observer import OBSERVER_VARIANTS
from ._scenario import (
    BOUNDS,
    Scenario,
    ScenarioError,
    _design_verdicts,
    build,
    check_concrete,
    design_of,
    design_passing,
    out_of_bounds,
    raise_failed_checks,
    read_text,
    require_int,
    require_seed,
    scenario_to_toml,
    switched_off_because,
    touches_design,
)
from ._simulate import SimulationConfig, Status, simulate

PerturbationKind = Literal["uniform", "normal", "grid", "structural"]
KINDS = ("uniform", "normal", "grid", "structural")
# static settings that a sweep may vary by compiling one variant per value
STRUCTURAL = (
    "network.hidden",
    "network.window",
    "network.delay",
    "compensator.enabled",
    "observer.variant",
)
METRICS = (
    "status",
    "t_diverged",
    "rms_error",
    "max_error",
    "max_u",
    "max_u_nn",
    "norm_M",
    "norm_N",
)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """One perturbed setting of a scenario.

    Parameters
    ----------
    path
        Dotted path of a numeric leaf (``"plant.z1_z1"``, ``"command.amplitude"``,
        ``"network.F"``, ``"network.init_scale"``, ...), or ``"plant.*"`` for every
        plant coefficient; for ``structural``, one of :data:`STRUCTURAL`.
    kind
        ``"uniform"``: ``U(low, high)``, or with ``relative`` the nominal value times
        ``1 + U(-relative, relative)``. ``"normal"``: ``N(mean, std)`` (``mean``
        defaults to the nominal value; ``relative`` gives ``std = relative |nominal|``).
        ``"grid"``: each value of ``values``; several grids form their Cartesian product
        (a 2-D grid gives a map). ``"structural"``: one compiled variant per value.
    low, high, relative, mean, std, values
        The draw's parameters, as above. For a vector or matrix setting each may be a
        number or an array of the setting's shape (entry by entry).
    shared
        For a random draw of a vector or matrix setting: ``False`` (the default) draws
        every entry independently; ``True`` draws one number for all of them, so the
        entries move together (a matrix scaled as a whole keeps its symmetry, and with
        ``relative < 1`` its definiteness).
    """

    path: str
    kind: PerturbationKind = "uniform"
    low: float | None = None
    high: float | None = None
    relative: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple | None = None
    shared: bool = False

    def settings(self) -> dict[str, Any]:
        """The fields by name, ``shared`` only where it is set: as before it existed, so
        that the fingerprints of sweep and tuning folders written then still match."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "shared" or self.shared
        }

    def __repr__(self) -> str:  # tuning's saved state compares it (`settings`)
        return f"Perturbation({', '.join(f'{k}={v!r}' for k, v in self.settings().items())})"

    def __post_init__(self):
        if not isinstance(self.path, str):
            raise ScenarioError("perturbation.path", f"must be a string, got {self.path!r}")
        key = f"perturbation {self.path!r}"
        if not isinstance(self.shared, bool | np.bool_):
            raise ScenarioError(f"{key}.shared", f"must be true or false, got {self.shared!r}")
        if self.shared and self.kind not in ("uniform", "normal"):
            raise ScenarioError(f"{key}.shared", "applies to random draws (uniform, normal) only")
        for name in ("low", "high", "relative", "mean", "std"):
            value = getattr(self, name)
            if value is not None:  # an array for a setting that is one
                _finite_number(f"{key}.{name}", value, scalar=False)
        std = self.std
        if std is not None and not isinstance(std, jax.core.Tracer) and np.any(np.less(std, 0)):
            raise ScenarioError(f"{key}.std", f"must be >= 0, got {self.std}")
        if self.kind not in KINDS:
            raise ScenarioError(key, f"kind must be one of {KINDS}, got {self.kind!r}")
        # a field the kind does not read would be dropped without a word (found by a
        # review in session 23: `normal` with low/high ran untruncated)
        for name in ("low", "high", "relative", "mean", "std", "values"):
            if getattr(self, name) is not None and name not in _USES[self.kind]:
                raise ScenarioError(
                    f"{key}.{name}",
                    f"does not apply to kind = {self.kind!r}, which takes "
                    f"{', '.join(_USES[self.kind])}",
                )
        either = {"uniform": ("low", "high"), "normal": ("std",)}.get(self.kind, ())
        if self.relative is not None and any(getattr(self, n) is not None for n in either):
            raise ScenarioError(
                f"{key}.relative", f"give {' and '.join(either)}, or relative, not both"
            )
        if self.kind == "uniform":
            if self.relative is None and (self.low is None or self.high is None):
                raise ScenarioError(key, "uniform needs low and high, or relative")
            if self.relative is None and not _holds(np.less_equal, self.low, self.high):
                raise ScenarioError(key, f"uniform needs low <= high, got {self.low} > {self.high}")
            if self.relative is None and not _holds(
                lambda h, lo: np.isfinite(h - lo), self.high, self.low
            ):
                # the draw low + (high - low) u would be inf (found in session 21)
                raise ScenarioError(key, "uniform needs a finite high - low, which overflows here")
            if self.relative is not None and not _holds(np.greater_equal, self.relative, 0.0):
                raise ScenarioError(key, "relative must be >= 0")
        if self.kind == "normal" and self.std is None and self.relative is None:
            raise ScenarioError(key, "normal needs std, or relative")
        if std is not None and not _holds(lambda s: np.isfinite(16.0 * s), std):
            # a normal draw lies within 9 std in float64; 16 std must not overflow
            raise ScenarioError(f"{key}.std", f"is too large: 16 std overflows, got {std}")
        if self.kind in ("grid", "structural"):
            if isinstance(self.values, str) or not isinstance(
                self.values, Sequence | np.ndarray | jax.Array
            ):
                raise ScenarioError(f"{key}.values", f"must be a list, got {self.values!r}")
            if not len(self.values):
                raise ScenarioError(key, f"{self.kind} needs a non-empty list of values")
            object.__setattr__(self, "values", tuple(self.values))
        if self.kind == "structural" and self.path not in STRUCTURAL:
            raise ScenarioError(key, f"structural paths are {STRUCTURAL}")
        if self.kind == "grid":
            for v in self.values:
                _finite_number(f"{key}.values", v)
        if self.kind == "structural":
            for v in self.values:
                _check_structural(f"{key}.values", self.path, v)
        if self.kind != "structural" and self.path in STRUCTURAL:
            raise ScenarioError(key, f"{self.path} is structural: use kind = 'structural'")


#: the fields each kind reads
_USES = {
    "uniform": ("low", "high", "relative"),
    "normal": ("mean", "std", "relative"),
    "grid": ("values",),
    "structural": ("values",),
}


def _holds(test, *args) -> bool:
    """``test(*args)`` for every entry (vector settings take vector bounds); ``True``
    for traced arguments (not known here). Overflow in ``test`` is not a warning."""
    if any(isinstance(a, jax.core.Tracer) for a in args):
        return True
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.all(test(*(np.asarray(a, float) for a in args))))


def default_perturbations(scenario: Scenario) -> list[Perturbation]:
    """+/-20 % uniform on every plant coefficient, command amplitude ``U[0.5, 2.0]``.

    Parameters
    ----------
    scenario
        Unused: the same perturbations for every scenario (the argument keeps the
        signature of a scenario-dependent default).
    """
    del scenario
    return [
        Perturbation("plant.*", "uniform", relative=0.2),
        Perturbation("command.amplitude", "uniform", low=0.5, high=2.0),
    ]


# -- paths into a scenario ---------------------------------------------------------------


def _get(tree: Any, path: str) -> Any:
    for part in path.split("."):
        if not hasattr(tree, part):
            raise ScenarioError(path, f"no such setting ({part!r} not found)")
        tree = getattr(tree, part)
    return tree


#: set by the sweep itself, a fresh noise realisation per run (see :func:`perturbed`)
NOISE_SEED = "disturbance.noise_seed"


def _numeric_paths(scenario: Scenario, path: str) -> list[str]:
    if path.endswith(".*"):
        base = path[:-2]
        obj = _get(scenario, base)
        return [
            f"{base}.{f.name}"
            for f in dataclasses.fields(obj)
            if not f.metadata.get("static", False)
            and eqx.is_array(getattr(obj, f.name))
            and jnp.ndim(getattr(obj, f.name)) == 0
            # integer settings (seeds) by name only: a relative draw of one is none
            and not jnp.issubdtype(getattr(obj, f.name).dtype, jnp.integer)
        ]
    if path == NOISE_SEED:
        raise ScenarioError(
            path,
            "is set by the sweep itself, a fresh noise realisation for every run; it "
            "cannot be perturbed",
        )
    leaf = _get(scenario, path)
    if not eqx.is_array(leaf):
        raise ScenarioError(
            path,
            "is not a numeric setting of this scenario (None or static); set it in the scenario first",
        )
    return [path]


def _set(scenario: Scenario, path: str, value: Any) -> Scenario:
    parts = path.split(".")
    return eqx.tree_at(
        lambda s: _get(s, ".".join(parts)), scenario, value, is_leaf=lambda x: x is None
    )


def _replace_static(scenario: Scenario, path: str, value: Any) -> Scenario:
    section, name = path.split(".")
    sub = getattr(scenario, section)
    return dataclasses.replace(scenario, **{section: dataclasses.replace(sub, **{name: value})})


# -- the plan: which runs, which draws ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """The fully resolved sweep: numeric draws, grid, structural variants, sizes."""

    draws: tuple[tuple[str, Perturbation], ...]  # (resolved path, perturbation)
    grids: tuple[tuple[str, tuple[float, ...]], ...]
    variants: tuple[tuple[tuple[str, Any], ...], ...]  # ((path, value), ...) per variant
    n: int  # draws per grid point and variant
    shapes: tuple[tuple[int, ...], ...] = ()  # of each draw's setting (default: scalars)

    @property
    def grid_points(self) -> int:
        return math.prod(len(v) for _, v in self.grids) if self.grids else 1

    @property
    def runs_per_variant(self) -> int:
        return self.n * self.grid_points

    @property
    def total_runs(self) -> int:
        return self.runs_per_variant * len(self.variants)

    @property
    def param_names(self) -> tuple[str, ...]:
        """The columns of ``runs["params"]``: each drawn setting, a vector or matrix
        entry by entry (``plant_x0[0]``), then the grids."""
        shapes = self.shapes or ((),) * len(self.draws)
        names = []
        for (path, _), shape in zip(self.draws, shapes, strict=True):
            names += (
                [path]
                if shape == ()
                else [f"{path}[{','.join(map(str, i))}]" for i in np.ndindex(*shape)]
            )
        return tuple(names) + tuple(p for p, _ in self.grids)


def _finite_number(key: str, value: Any, *, scalar: bool = True) -> None:
    """Raise :class:`ScenarioError` naming ``key`` unless ``value`` is a finite real
    number (a bool is not; with ``scalar`` false, a NumPy or JAX array of them, but not a
    list: a perturbation is hashed). A traced value passes."""
    if isinstance(value, jax.core.Tracer):
        return
    a = None if isinstance(value, str | bool | list | tuple) else np.asarray(value)
    if a is None or (scalar and a.ndim != 0) or a.dtype.kind not in "iuf":
        raise ScenarioError(key, f"must be a number, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(key, f"must be finite, got {value!r}")


def _check_structural(key: str, path: str, value: Any) -> None:
    """The value of a structural variant is of the kind its setting takes (its bounds
    are checked by :func:`make_plan`)."""
    if path in ("network.hidden", "network.window"):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ScenarioError(key, f"must be an integer, got {value!r}")
    elif path == "network.delay":
        _finite_number(key, value)
    elif path == "compensator.enabled":
        if not isinstance(value, bool):
            raise ScenarioError(key, f"must be true or false, got {value!r}")
    elif path == "observer.variant" and value not in OBSERVER_VARIANTS:
        raise ScenarioError(key, f"must be one of {OBSERVER_VARIANTS}, got {value!r}")


def _reach(p: Perturbation, nominal: Any) -> tuple:
    """The extreme values a random draw can take (none for a normal draw, which is
    unbounded, or a relative draw of a traced nominal)."""
    if p.kind != "uniform":
        return ()
    if p.relative is None:
        return (p.low, p.high)
    if isinstance(nominal, jax.core.Tracer):
        return ()
    return tuple(float(nominal) * (1 + s * p.relative) for s in (-1, 1))


def _check_reach(key: str, path: str, values: Sequence[Any]) -> None:
    """Every value a sweep gives setting ``path`` lies within its :data:`BOUNDS`."""
    for v in values:
        if bad := out_of_bounds(path, v):
            raise ScenarioError(key, f"reaches {bad[0]}, but {path}: {bad[1]}")


def perturbation_list(perturbations: Any) -> list[Perturbation]:
    """``perturbations`` as a list (a generator is read once), checked to hold
    :class:`Perturbation` s only."""
    items = None
    if not isinstance(perturbations, Perturbation | str):
        try:
            items = list(perturbations)
        except TypeError:
            pass
    if items is None or not all(isinstance(p, Perturbation) for p in items):
        raise ScenarioError(
            "perturbations", f"must be a list of Perturbation, got {one_line(perturbations, 120)}"
        )
    return items


#: run indices are int32 (``fold_in(key, index)``, the results' ``index``)
MAX_RUN_INDEX = 2**31 - 1


def make_plan(scenario: Scenario, perturbations: Sequence[Perturbation], n: int) -> SweepPlan:
    """Resolve paths (``plant.*``), grids and structural variants."""
    require_instance("scenario", scenario, Scenario)
    require_int("n", n, 1, maximum=MAX_RUN_INDEX)
    perturbations = perturbation_list(perturbations)
    draws, grids, structural = [], [], []
    for p in perturbations:
        if p.kind == "structural":
            structural.append(p)
        elif p.kind == "grid":
            if p.path.endswith("*"):
                raise ScenarioError(p.path, "a grid needs one setting, not a wildcard")
            (path,) = _numeric_paths(scenario, p.path)
            grids.append((path, tuple(float(v) for v in p.values)))
        else:
            draws += [(path, p) for path in _numeric_paths(scenario, p.path)]
    draws = _drop_what_cannot_vary(scenario, draws, grids)
    for path, p in draws:
        nominal = _get(scenario, path)
        _check_draw_shapes(f"perturbation {p.path!r}", path, p, np.shape(nominal))
        if jnp.issubdtype(jnp.result_type(nominal), jnp.integer):
            if p.kind != "uniform" or p.relative is not None:
                raise ScenarioError(
                    f"perturbation {p.path!r}",
                    f"{path} is an integer setting: it takes kind = 'uniform' with low and "
                    "high, or a grid of whole numbers",
                )
            for name in ("low", "high"):
                v = getattr(p, name)
                if v is not None and not float(np.max(np.abs(v - np.round(v)))) == 0:
                    raise ScenarioError(
                        f"perturbation {p.path!r}.{name}",
                        f"{path} is an integer setting: give whole numbers, got {v}",
                    )
        if path in BOUNDS:  # all scalars
            _check_reach(f"perturbation {p.path!r}", path, _reach(p, _get(scenario, path)))
    # a value given twice ran twice, and the grid's maps then could not place it
    for key, values in grids + [(p.path, p.values) for p in structural]:
        seen = [v for i, v in enumerate(values) if v in values[:i]]
        if seen:
            raise ScenarioError(
                f"perturbation {key!r}.values", f"gives {seen[0]!r} twice; give each value once"
            )
    for path, grid in grids:
        if jnp.issubdtype(jnp.result_type(_get(scenario, path)), jnp.integer):
            bad = [v for v in grid if v != round(v)]
            if bad:  # it ran the truncated seed and recorded this value
                raise ScenarioError(
                    f"perturbation {path!r}.values",
                    f"{path} is an integer setting: give whole numbers, got {bad[0]}",
                )
        _check_reach(f"perturbation {path!r}.values", path, grid)
    for p in structural:
        _check_reach(f"perturbation {p.path!r}.values", p.path, p.values)
    names = [d for d, _ in draws] + [g for g, _ in grids]
    dup = {x for x in names if names.count(x) > 1}
    if dup:
        raise ScenarioError(f"perturbation {sorted(dup)[0]!r}", "is perturbed twice")
    combos = itertools.product(*[[(p.path, v) for v in p.values] for p in structural])
    variants = tuple(tuple(c) for c in combos) or ((),)
    shapes = tuple(tuple(np.shape(_get(scenario, path))) for path, _ in draws)
    return SweepPlan(tuple(draws), tuple(grids), variants, n, shapes)


def _not_a_number_about(scenario: Scenario, path: str, p: Perturbation) -> str | None:
    """Why a draw ``p`` about the nominal value of ``path`` is not a number (a relative
    draw, or a normal one without ``mean``, of an infinite setting), or ``None``."""
    nominal = _get(scenario, path)
    about_nominal = p.relative is not None or (p.kind == "normal" and p.mean is None)
    if not about_nominal or isinstance(nominal, jax.core.Tracer):
        return None
    if np.all(np.isfinite(np.asarray(nominal))):
        return None
    return (
        f"{path} is {one_line(np.asarray(nominal).tolist())} in the scenario, and a draw "
        "about a value that is not finite is not a number: give low and high"
        + (" (or mean and std)" if p.kind == "normal" else "")
    )


def _drop_what_cannot_vary(scenario: Scenario, draws: list, grids: list) -> list:
    """The draws, less the settings whose runs could not differ: a draw about
    an infinite value (all NaN or inf) or a setting that is switched off
    (:func:`~nmp_jax._scenario.switched_off_because`). A setting named is an error
    naming the perturbation (a grid always names its setting); a wildcard
    (``disturbance.*``) leaves it out, and one that leaves out everything is an error."""
    named = {}
    for path, p in draws:
        if reason := _not_a_number_about(scenario, path, p):
            named[(path, p.path)] = reason
    varied = {d for d, p in draws if (d, p.path) not in named} | {g for g, _ in grids}
    for path, key in [(d, p.path) for d, p in draws] + [(g, g) for g, _ in grids]:
        if (path, key) not in named and (
            reason := switched_off_because(scenario, path, varied=varied)
        ):
            named[(path, key)] = f"{path} has no effect: {reason}"
    for (_, key), reason in named.items():
        if not key.endswith(".*"):
            raise ScenarioError(f"perturbation {key!r}", reason)
    kept = [(d, p) for d, p in draws if (d, p.path) not in named]
    for key in {p.path for _, p in draws if p.path.endswith(".*")}:
        if not any(p.path == key for _, p in kept):
            reasons = "; ".join(r for (_, k), r in named.items() if k == key)
            raise ScenarioError(
                f"perturbation {key!r}", f"matches no setting it can vary ({reasons})"
            )
    return kept


def _check_draw_shapes(key: str, path: str, p: Perturbation, shape: tuple[int, ...]) -> None:
    # each bound is a number or an array of the setting's shape (or one broadcasting to it)
    for name in ("low", "high", "relative", "mean", "std"):
        v = getattr(p, name)
        if v is None:
            continue
        try:
            fits = np.broadcast_shapes(np.shape(v), shape) == shape
        except ValueError:
            fits = False
        if not fits:
            raise ScenarioError(
                f"{key}.{name}",
                f"has shape {np.shape(v)}, which does not fit {path} (shape {shape})",
            )


def draw_varies(p: Perturbation, nominal: Any) -> bool:
    """Whether the random draw ``p`` of a setting whose nominal value is ``nominal`` can
    differ between runs (a zero spread draws one value for every run), branch for
    branch as :func:`_draw` draws. ``nominal`` traced or ``None`` (a real setting whose
    value is not known, such as a tuned one): a relative draw of it counts as varying."""

    def some(x) -> bool:  # any entry (vector bounds, entry by entry)
        return bool(np.any(np.asarray(x)))

    if nominal is not None and jnp.issubdtype(jnp.result_type(nominal), jnp.integer):
        if p.kind != "uniform" or p.relative is not None:
            return True  # not a draw of an integer setting: `make_plan` names it
        return some(np.asarray(p.low, int) != np.asarray(p.high, int))
    if p.kind == "uniform" and p.relative is None:
        return some(np.not_equal(p.high, p.low))
    if p.kind == "normal" and p.std is not None:
        return some(np.not_equal(p.std, 0))
    if not some(np.not_equal(p.relative, 0)):
        return False
    if nominal is None or isinstance(nominal, jax.core.Tracer):
        return True
    return some(np.not_equal(p.relative, 0) & np.not_equal(nominal, 0))


#: matrix settings that must stay symmetric: Q of the Lyapunov equation (11), the LQR's
#: state weight
SYMMETRIC = ("Q", "compensator.lqr_Q")


def _draw(nominal: jax.Array, p: Perturbation, key: jax.Array) -> jax.Array:
    dtype = jnp.result_type(nominal)
    # one random number per entry of a vector setting, or one for all (`shared`)
    shape = () if p.shared else jnp.shape(nominal)
    if jnp.issubdtype(dtype, jnp.integer):
        # integer settings (seeds): uniform integers in [low, high] (make_plan refuses
        # other draws of them)
        # [low - 1, high) + 1: `high + 1` would wrap at the largest seed (2**31 - 1) in
        # int32; the same draws as on [low, high + 1) (randint reads the span only)
        lo, hi = (np.asarray(b, np.int64).astype(dtype) for b in (np.subtract(p.low, 1), p.high))
        v = jax.random.randint(key, shape, lo, hi, dtype) + 1
    elif p.kind == "uniform":
        u = jax.random.uniform(key, shape, dtype)
        if p.relative is not None:
            v = nominal * (1 + p.relative * (2 * u - 1))
        else:
            v = p.low + (p.high - p.low) * u
    else:
        mean = nominal if p.mean is None else p.mean
        std = p.std if p.std is not None else p.relative * jnp.abs(nominal)
        v = mean + std * jax.random.normal(key, shape, dtype)
    v = jnp.broadcast_to(v, jnp.shape(nominal)).astype(dtype)
    if p.path in SYMMETRIC:  # drawn above the diagonal, mirrored below
        v = jnp.triu(v) + jnp.triu(v, 1).T
    return v


def perturbed(
    scenario: Scenario, plan: SweepPlan, index: jax.Array, key: jax.Array
) -> tuple[Scenario, jax.Array]:
    """The scenario of run ``index`` (within a variant) and its drawn parameters.

    Traceable. Run ``index`` sits at grid point ``index // n`` (row-major over the
    grids); its random draws use ``fold_in(fold_in(key, index), i)`` for the i-th
    perturbed setting, so they do not depend on chunking or devices.
    """
    run_key = jax.random.fold_in(key, index)
    values = []
    for i, (path, p) in enumerate(plan.draws):
        v = _draw(jnp.asarray(_get(scenario, path)), p, jax.random.fold_in(run_key, i))
        scenario = _set(scenario, path, v)
        values.append(jnp.ravel(jnp.asarray(v, float)))  # a vector setting: entry by entry
    sizes = [len(grid) for _, grid in plan.grids]
    strides = [math.prod(sizes[i + 1 :]) for i in range(len(sizes))]
    g = index // plan.n
    for (path, grid), stride in zip(plan.grids, strides, strict=False):
        v = jnp.asarray(grid, dtype=float)[(g // stride) % len(grid)]
        scenario = _set(scenario, path, v.astype(jnp.result_type(_get(scenario, path))))
        values.append(jnp.reshape(v, (1,)))
    # a fresh noise realisation per run (used only if the scenario has noise)
    noise_key = jax.random.fold_in(run_key, len(plan.draws))
    seed = jax.random.randint(noise_key, (), 0, 2**31 - 1, jnp.int32)
    scenario = _set(scenario, NOISE_SEED, seed)
    params = jnp.concatenate(values) if values else jnp.zeros((0,))
    return scenario, params


def nominal_scenario(scenario: Scenario) -> Scenario:
    """The nominal loop of a scenario: the linear controller alone (no NN, no
    Section 4 compensator). ``Q`` and an explicit observer ``K`` belong to the adaptive
    element (and are sized for the compensated error), so they are dropped.

    Parameters
    ----------
    scenario
        The scenario whose nominal loop is wanted.
    """
    return dataclasses.replace(
        scenario,
        network=dataclasses.replace(scenario.network, enabled=False),
        compensator=dataclasses.replace(scenario.compensator, enabled=False),
        observer=dataclasses.replace(scenario.observer, K=None),
        Q=None,
    )


def _trace_config(
    config: SimulationConfig, sample_period: float, traces: int | None
) -> SimulationConfig:
    if not traces:
        # keep one sample only: the metrics are accumulated at full resolution anyway
        K = config.num_samples(sample_period)
        return dataclasses.replace(config, save_every=K)
    K = config.num_samples(sample_period)
    if K % traces:
        raise ScenarioError("traces", f"must divide the number of samples {K} (t1 / Ts)")
    return dataclasses.replace(config, save_every=K // traces)


def _designs(scenario: Scenario, plan: SweepPlan) -> tuple[Design, Design] | None:
    """The NN and nominal loops' designs, computed once, outside the chunks' programs
    (one compile per design structure), unless a perturbed setting feeds the design:
    then each run designs its own loop, inside them."""
    if any(touches_design(path) for path, _ in (*plan.draws, *plan.grids)):
        return None
    return design_of(scenario, checks=False), design_of(nominal_scenario(scenario), checks=False)


def _paired_fn(scenario: Scenario, plan: SweepPlan, key: jax.Array, traces: int | None):
    """``(index, loops)`` -> (NN metrics, nominal metrics, params[, traces]), for one
    variant; ``loops`` holds each loop's design and whether it passes its checks."""
    config = _trace_config(scenario.simulation, scenario.sample_period, traces)

    def loop(sc, design, ok):
        r = simulate(build(sc, checks=False, design=design), config)
        m = run_metrics(r)
        m["status"] = jnp.where(ok, m["status"], Status.DESIGN_FAILED).astype(m["status"].dtype)
        return r, m

    def one(index, loops):
        sc, params = perturbed(scenario, plan, index, key)
        (d_nn, ok_nn), (d_nom, ok_nom) = loops
        r_nn, m_nn = loop(sc, d_nn, ok_nn)
        r_nom, m_nom = loop(nominal_scenario(sc), d_nom, ok_nom)
        out = {
            "params": params,
            **{f"nn_{k}": v for k, v in m_nn.items()},
            **{f"nominal_{k}": v for k, v in m_nom.items()},
        }
        if traces:
            out |= {
                "trace_t": r_nn.t,
                "trace_y_ref": r_nn.y_ref,
                "trace_y_nn": r_nn.y,
                "trace_y_nominal": r_nom.y,
            }
        return out

    return one


@strongly_typed
@eqx.filter_jit
def _drawn_designs(scenario, plan, key, indices):
    """Each run's designs of both loops, with their checks' verdicts, where a drawn
    setting feeds the design (the base values are checked eagerly). A program of its
    own, on one device: with the designs inside the chunks' program, XLA:CPU deadlocked
    when two CPU devices ran it at once (seen with 1-2 pool threads; pool threads
    blocked in the designs' loops)."""

    def one(index):
        sc, _ = perturbed(scenario, plan, index, key)
        return design_passing(sc), design_passing(nominal_scenario(sc))

    return jax.vmap(one)(indices)


@strongly_typed
@eqx.filter_jit
def _run_chunk(scenario, plan, key, traces, loops, indices):
    # one compiled chunk per structure: later sweeps of the same structure reuse it.
    # `loops`: the variant's designs, or each run's (batched, from _drawn_designs)
    one = _paired_fn(scenario, plan, key, traces)
    if loops.batched:
        return jax.vmap(one)(indices, loops.designs)
    return jax.vmap(lambda i: one(i, loops.designs))(indices)


class _Loops(eqx.Module):
    designs: tuple
    batched: bool = eqx.field(static=True)


# -- execution --------------------------------------------------------------------------


def draws_changed(scenario: Scenario, perturbations: Sequence[Perturbation]) -> bool:
    """Whether ``perturbations`` draw what session 22 draws otherwise than before: a
    vector or matrix setting (its entries apart), or a setting that feeds the design
    (each run's design checked). A folder written before with such draws does not
    resume; one with scalar draws only does."""
    plan = make_plan(scenario, perturbations, 1)
    paths = [path for path, _ in (*plan.draws, *plan.grids)]
    return any(shape != () for shape in plan.shapes) or any(touches_design(q) for q in paths)


def _fingerprint(scenario: Scenario, perturbations, n, seed, chunk_size, traces) -> str:
    spec = {
        "scenario": scenario_to_toml(scenario),
        "perturbations": [p.settings() for p in perturbations],
        "n": n,
        "seed": seed,
        "chunk_size": chunk_size,
        "traces": traces,
    }
    if draws_changed(scenario, perturbations):
        spec["draws"] = 2
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def _atomic_savez(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


@dataclasses.dataclass
class SweepResult:
    """Per-run arrays (``runs``: name -> array, one row per run) and the summary.

    Parameters
    ----------
    runs
        Name -> array, one row per run, as written to ``runs.npz``: ``index``, the draws
        (``params``), and each loop's status, divergence time and metrics (``nn_status``,
        ``nominal_rms_error``, ...).
    summary
        The statistics written to ``summary.json``.
    plan
        The plan the runs were drawn from (its draws, grids and structural variants).
    """

    runs: dict[str, np.ndarray]
    summary: dict[str, Any]
    plan: SweepPlan

    def save(self, out: str | Path) -> None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _atomic_savez(out / "runs.npz", **self.runs)
        # strict JSON: a non-finite number (a drawn parameter, a statistic) is null
        text = json.dumps(finite_or_none(self.summary), indent=2, allow_nan=False)
        (out / "summary.json").write_text(text)


def sweep(
    scenario: Scenario,
    perturbations: Sequence[Perturbation] | None = None,
    n: int = 1000,
    key: int = 0,
    *,
    chunk_size: int = 256,
    out: str | Path | None = None,
    resume: bool = True,
    traces: int | None = None,
    devices: Sequence[jax.Device] | None = None,
    progress: bool = True,
    first_index: int = 0,
) -> SweepResult:
    """Run a paired Monte Carlo sweep.

    Parameters
    ----------
    scenario
        The nominal scenario.
    perturbations
        What to perturb (:class:`Perturbation`); default :func:`default_perturbations`.
    n
        Draws per grid point and structural variant (just ``n`` runs without grids).
    key
        Seed of the draws.
    chunk_size
        Runs per ``vmap`` chunk (rounded up to a multiple of the device count); a chunk
        holds at most a variant's runs, rounded up the same way.
    out
        Folder for the chunk files (``chunks/``), ``runs.npz`` and ``summary.json``.
        Every finished chunk is written as it completes; with ``resume`` a rerun with
        the same settings skips the chunks already on disk.
    resume
        Reuse finished chunks in ``out`` (only if the settings match).
    traces
        Keep this many down-sampled trace intervals of ``y`` per run (``None``: none).
    devices
        Devices to shard chunks over (default: all of ``jax.devices()``, which after
        ``jax.distributed.initialize()`` spans every process). With several processes,
        each calls ``sweep`` with the same arguments; every one gets the whole result,
        and process 0 alone writes ``out``, which must be a folder all of them can read
        (a resumed sweep reads its finished chunks from there).
    progress
        Show a tqdm bar (runs done, runs per second, ETA).
    first_index
        Index of the first draw (draws ``first_index, first_index + 1, ...``): held-out
        evaluations use indices disjoint from a training batch. Not with grids.

    Returns
    -------
    SweepResult
    """
    if perturbations is None:
        perturbations = default_perturbations(scenario)
    else:
        perturbations = perturbation_list(perturbations)
    check_concrete(scenario)  # make_plan leaves it to its callers (objectives call it often)
    plan = make_plan(scenario, perturbations, n)
    require_int("chunk_size", chunk_size, 1)
    require_int("first_index", first_index, 0, maximum=MAX_RUN_INDEX - n + 1)
    require_seed("key", key)
    require_int("traces", traces, 1, optional=True)
    if first_index and plan.grids:
        raise ScenarioError("first_index", "cannot offset the draws of a grid sweep")
    # several JAX processes (jax.distributed): all compute every chunk together, all
    # gather its results; process 0 alone writes (``out`` on a filesystem all can read)
    lead = jax.process_index() == 0
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    if not nd or not all(isinstance(d, jax.Device) for d in devices):
        raise ScenarioError("devices", f"must be a non-empty list of jax devices, got {devices!r}")
    chunk_size = max(nd, int(math.ceil(chunk_size / nd)) * nd)
    asked = chunk_size  # the fingerprint's, as before the cap: such a folder still resumes
    # no chunk longer than a variant's runs (to a multiple of the devices): padding
    # computes runs that are dropped
    chunk_size = min(chunk_size, max(nd, int(math.ceil(plan.runs_per_variant / nd)) * nd))
    mesh = Mesh(np.array(devices), ("runs",))
    sharding = NamedSharding(mesh, PartitionSpec("runs"))
    base_key = jax.random.PRNGKey(key)
    chunk_dir = None
    if out is not None:
        out = Path(out)
        chunk_dir = out / "chunks"
        chunk_dir.mkdir(parents=True, exist_ok=True)
        fp = _fingerprint(scenario, perturbations, n, (key, first_index), asked, traces)
        manifest = out / "sweep.json"
        if manifest.exists() and resume:
            try:
                old = json.loads(manifest.read_text())
            except ValueError as e:
                raise ScenarioError(
                    str(manifest),
                    f"is not a sweep's manifest ({e}); use another --out or --no-resume",
                ) from None
            if not isinstance(old, dict) or old.get("fingerprint") != fp:
                raise ScenarioError(
                    str(manifest),
                    "an existing sweep with other settings is in this folder; use another --out or --no-resume",
                )
        elif not resume and lead:
            for f in chunk_dir.glob("chunk_*.npz"):
                f.unlink()
        if lead:
            manifest.write_text(
                json.dumps({"fingerprint": fp, "total_runs": plan.total_runs, "chunk_size": asked})
            )

    bar = None
    if progress and lead:
        from tqdm.auto import tqdm

        bar = tqdm(total=plan.total_runs, unit="run", desc="sweep", smoothing=0.1)

    parts: list[dict[str, np.ndarray]] = []
    R = plan.runs_per_variant
    chunk_id = 0
    for vi, variant in enumerate(plan.variants):
        sc = scenario
        for path, value in variant:
            sc = _replace_static(sc, path, value)
        if variant:  # a variant's sizes are checked when its loop is assembled
            try:
                eqx.filter_eval_shape(lambda s: build(s, checks=False), sc)
            except ValueError as e:
                settings = ", ".join(f"{p} = {v!r}" for p, v in variant)
                raise ScenarioError(f"perturbation variant {settings}", str(e)) from None
        # the design checks (the chunks' programs run without them), at the base values
        for s in (sc, nominal_scenario(sc)):
            raise_failed_checks(s, _design_verdicts(s)[1])
        designs = _designs(sc, plan)
        for start in range(0, R, chunk_size):
            stop = min(R, start + chunk_size)
            path = None if chunk_dir is None else chunk_dir / f"chunk_{chunk_id:06d}.npz"
            chunk_id += 1
            if path is not None and resume and path.exists():
                expected = first_index + np.arange(start, stop), vi, len(plan.param_names)
                parts.append(_read_chunk(path, *expected, parts[0] if parts else None))
                if bar is not None:
                    bar.update(stop - start)
                continue
            idx = np.arange(start, start + chunk_size)
            idx = first_index + np.minimum(idx, R - 1)  # pad the last chunk; dropped below
            idx = idx.astype(jnp.asarray(0).dtype)
            # the computation follows the sharding of its input across the devices
            if designs is None:
                # on this process's default device, then sharded as the runs are
                drawn = jax.device_get(_drawn_designs(sc, plan, base_key, idx))
                loops = _Loops(_shard_runs(drawn, sharding), batched=True)
            else:
                loops = _Loops(tuple((d, jnp.asarray(True)) for d in designs), batched=False)
            idx = jax.make_array_from_callback(idx.shape, sharding, lambda i, idx=idx: idx[i])
            res = _gather(_run_chunk(sc, plan, base_key, traces, loops, idx))
            res = {k: v[: stop - start] for k, v in res.items()}
            res["index"] = first_index + np.arange(start, stop)
            res["variant"] = np.full(stop - start, vi)
            parts.append(res)
            if path is not None and lead:
                _atomic_savez(path, **res)
            if bar is not None:
                bar.update(stop - start)
    if bar is not None:
        bar.close()
    runs = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    result = SweepResult(runs=runs, summary=summarize(runs, plan), plan=plan)
    if out is not None and lead:
        result.save(out)
    return result


#: what every chunk holds (and ``trace_*`` where the sweep saves traces)
CHUNK_KEYS = frozenset(
    {"index", "variant", "params"} | {f"{lp}_{m}" for lp in ("nn", "nominal") for m in METRICS}
)


def _read_chunk(
    path: Path, index: np.ndarray, variant: int, n_params: int, like: dict | None
) -> dict[str, np.ndarray]:
    """A finished chunk that a resumed sweep reads back, checked to be the chunk of these
    runs (``index``, ``variant``): a truncated file, another command's ``.npz`` or
    garbage is an error naming the file (they were internal errors, or NumPy's
    message on pickles, before session 23)."""
    fix = "delete it to run its runs again, or use --no-resume"
    try:
        with np.load(path, allow_pickle=False) as f:
            part = dict(f)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise ScenarioError(
            str(path), f"cannot be read as a sweep chunk ({one_line(str(e), 60)}); {fix}"
        ) from None
    keys = set(part)
    problem = None
    if not CHUNK_KEYS <= keys or (like is not None and keys != set(like)):
        problem = f"holds other arrays ({sorted(keys ^ (set(like) if like else CHUNK_KEYS))[:3]})"
    elif any(np.shape(v)[:1] != index.shape for v in part.values()):
        problem = f"does not hold {index.size} runs"
    elif np.shape(part["params"])[1:] != (n_params,):
        problem = f"holds other parameters ({np.shape(part['params'])[1:]})"
    elif not (np.array_equal(part["index"], index) and np.all(part["variant"] == variant)):
        problem = f"holds other runs than {index[0]}-{index[-1]} of variant {variant}"
    if problem:
        raise ScenarioError(str(path), f"is not a chunk of this sweep: it {problem}; {fix}")
    return part


def _shard_runs(tree: Any, sharding: NamedSharding) -> Any:
    """The host arrays of ``tree`` (a leading axis of runs) as global arrays sharded
    over the runs, as the chunk's indices are."""

    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda i: a[i])

    return jax.tree_util.tree_map(put, tree)


def _gather(tree: dict[str, jax.Array]) -> dict[str, np.ndarray]:
    """A chunk's results as NumPy arrays in this process, from every process's shards."""
    if jax.process_count() == 1:
        return {k: np.asarray(v) for k, v in tree.items()}
    from jax.experimental import multihost_utils

    return {
        k: np.asarray(v) for k, v in multihost_utils.process_allgather(tree, tiled=True).items()
    }


# -- summary ----------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float] | None:
    """95 % Wilson score interval of a binomial proportion (``None`` if ``n = 0``)."""
    if not 0 <= successes <= n:
        raise ValueError(f"`successes` must lie in [0, n] = [0, {n}], got {successes}.")
    if n == 0:
        return None
    p = successes / n
    d = 1 + z**2 / n
    c = (p + z**2 / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def _quantiles(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    qs = (5, 25, 50, 75, 95)
    if x.size == 0:
        return {f"q{q:02d}": None for q in qs}
    return {f"q{q:02d}": float(np.percentile(x, q)) for q in qs}


def _loop_summary(runs: dict[str, np.ndarray], loop: str, mask: np.ndarray, ci: bool = True):
    """Counts by status, the bounded rate (with its Wilson interval, if ``ci``) and the
    quantiles of the RMS error and ``max |u|`` of the bounded runs, over ``mask``."""
    status = runs[f"{loop}_status"][mask]
    bounded = status == Status.FINISHED
    nb, N = int(bounded.sum()), int(mask.sum())
    interval = wilson_interval(nb, N) if ci else None
    return {
        "runs": N,
        "bounded": nb,
        "diverged": int((status == Status.DIVERGED).sum()),
        "solver_failure": int((status == Status.SOLVER_FAILURE).sum()),
        "design_failed": int((status == Status.DESIGN_FAILED).sum()),
        "bounded_rate": nb / N if N else None,
        "bounded_rate_ci95": list(interval) if interval else None,
        "rms_error": _quantiles(np.where(bounded, runs[f"{loop}_rms_error"][mask], np.nan)),
        "max_u": _quantiles(np.where(bounded, runs[f"{loop}_max_u"][mask], np.nan)),
    }


def _paired_summary(runs: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, Any]:
    """The NN loop against its nominal twin (the same draw), over ``mask``."""
    nn_ok = runs["nn_status"][mask] == Status.FINISHED
    nom_ok = runs["nominal_status"][mask] == Status.FINISHED
    both = nn_ok & nom_ok
    rn, rm = runs["nn_rms_error"][mask][both], runs["nominal_rms_error"][mask][both]
    rel = (rm - rn) / np.where(rm > 0, rm, np.nan)
    return {
        "both_bounded": int(both.sum()),
        "nn_better_fraction": float(np.mean(rn < rm)) if both.any() else None,
        "relative_rms_improvement": _quantiles(rel),
        "nn_only_bounded": int((nn_ok & ~nom_ok).sum()),
        "nominal_only_bounded": int((~nn_ok & nom_ok).sum()),
    }


#: how many diverged runs ``summary.json`` lists per loop (the counts are all of them)
LISTED_DIVERGED = 20


def summarize(runs: dict[str, np.ndarray], plan: SweepPlan, *, worst: int = 5) -> dict[str, Any]:
    """The sweep's summary (``summary.json``): bounded rates with 95 % Wilson intervals,
    RMS-error quantiles, the paired improvement, the worst cases and the first
    :data:`LISTED_DIVERGED` diverged runs of each loop (each by its draw index
    ``"run"``, as in ``runs["index"]``, and its ``"variant"`` where there are several).
    Every statistic is taken over finite values only; an empty set gives ``null``.

    Structural variants rerun the same draws, and the nominal loop (the controller
    alone) is the same in each of them, so ``"nominal"`` and its diverged runs are over
    one variant's runs. ``"nn"`` and ``"paired"`` pool the variants, with no interval
    for the pooled rate (its runs are not independent draws); ``"per_variant"`` has
    each variant's own, with its interval."""
    names = plan.param_names
    N = int(runs["index"].shape[0])
    out: dict[str, Any] = {"total_runs": N, "parameters": list(names)}
    several = len(plan.variants) > 1
    everything = np.ones(N, bool)
    of_variant = [runs["variant"] == j for j in range(len(plan.variants))] if several else []
    if several:
        out["variants"] = [dict(var) for var in plan.variants]

    def params_of(i):
        return {n: float(runs["params"][i, j]) for j, n in enumerate(names)} | (
            {"variant": int(runs["variant"][i])} if several else {}
        )

    # every STRUCTURAL setting is the adaptive loop's: the nominal loop (the controller
    # alone, nominal_scenario) is the same run in each variant (tested)
    scope = {"nn": everything, "nominal": of_variant[0] if several else everything}
    out["nn"] = _loop_summary(runs, "nn", everything, ci=not several)
    out["nominal"] = _loop_summary(runs, "nominal", scope["nominal"])
    out["paired"] = _paired_summary(runs, everything)
    if several:
        out["per_variant"] = [
            {"variant": dict(var), "nn": _loop_summary(runs, "nn", m),
             "paired": _paired_summary(runs, m)}
            for var, m in zip(plan.variants, of_variant, strict=True)
        ]  # fmt: skip
    rms_nn = np.where(runs["nn_status"] == Status.FINISHED, runs["nn_rms_error"], -np.inf)
    order = np.argsort(-rms_nn)[:worst]
    out["worst_bounded_nn"] = [
        {"run": int(runs["index"][i]), "rms_error": float(rms_nn[i]), **params_of(i)}
        for i in order
        if np.isfinite(rms_nn[i])
    ]
    for loop in ("nn", "nominal"):
        dead = np.flatnonzero((runs[f"{loop}_status"] != Status.FINISHED) & scope[loop])
        out[f"{loop}_diverged_runs"] = [
            {"run": int(runs["index"][i]), "status": Status(int(runs[f"{loop}_status"][i])).label,
             "t_diverged": finite_or_none(runs[f"{loop}_t_diverged"][i]), **params_of(i)}
            for i in dead[:LISTED_DIVERGED]
        ]  # fmt: skip
    # what summary.json holds, in memory too (a non-finite number is None)
    return finite_or_none(out)


def load_sweep_file(path: str | Path) -> tuple[list[Perturbation], dict[str, Any]]:
    """Read a sweep TOML: ``[[perturbation]]`` tables and an optional ``[sweep]`` table
    (``n``, ``seed``, ``chunk_size``, ``traces``).

    Parameters
    ----------
    path
        The TOML file; a bad one is a :class:`ScenarioError` naming the key.
    """
    from ._scenario import tomllib

    path = Path(path)
    try:
        data = tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(str(path), f"malformed TOML ({e})") from None
    unknown = set(data) - {"perturbation", "sweep"}
    if unknown:
        raise ScenarioError(sorted(unknown)[0], "unknown section; known: [sweep], [[perturbation]]")
    settings = data.get("sweep", {})
    if not isinstance(settings, dict):
        raise ScenarioError("sweep", "must be a table ([sweep])")
    tables = data.get("perturbation", [])
    if not (isinstance(tables, list) and all(isinstance(t, dict) for t in tables)):
        raise ScenarioError("perturbation", "must be tables ([[perturbation]])")
    lowest = {"n": 1, "seed": 0, "chunk_size": 1, "traces": 1}
    bad = set(settings) - set(lowest)
    if bad:
        raise ScenarioError(
            f"sweep.{sorted(bad)[0]}", "unknown key; known: n, seed, chunk_size, traces"
        )
    for k, v in settings.items():
        require_int(f"sweep.{k}", v, lowest[k])
    fields = {f.name for f in dataclasses.fields(Perturbation)}
    perts = []
    for i, table in enumerate(tables):
        extra = set(table) - fields
        if extra:
            raise ScenarioError(
                f"perturbation[{i}].{sorted(extra)[0]}", f"unknown key; known: {sorted(fields)}"
            )
        if "path" not in table:
            raise ScenarioError(f"perturbation[{i}]", "needs a path")
        try:
            perts.append(Perturbation(**table))
        except TypeError as e:
            raise ScenarioError(f"perturbation[{i}]", str(e)) from None
    return perts, settings
