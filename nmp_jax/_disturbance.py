"""Disturbances and faults of a robustness study: measurement noise, input disturbance,
actuator saturation, and a step change of the plant at a given time."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, PRNGKeyArray

from ._command import after
from ._fields import numeric, one_line, optional_numeric
from ._plant import AbstractPlant


class Disturbance(eqx.Module):
    """What the world adds to the nominal loop. All off by default.

    The switch times ``input_step_time`` and ``fault_time`` are read only through a
    comparison, so their derivative is 0 almost everywhere (``nj.tune`` refuses them).
    Concrete values are checked when the module is made (a ``ValueError`` naming the
    field); traced ones are not.

    Parameters
    ----------
    noise_std
        Standard deviation of the measurement noise on ``y`` (``None``: no noise, and
        no random numbers drawn). A fresh Gaussian sample is
        drawn at each sample instant and held over the interval (noise band-limited to
        the sample rate), so every consumer of the measurement (controller, observer,
        buffer) sees the same noisy ``y``; the plant and the reference model do not.
    noise_key
        PRNG key of the noise (per run; sample ``k`` uses ``fold_in(noise_key, k)``).
    input_constant
        A constant added to the plant input.
    input_step, input_step_time
        A step of size ``input_step`` added to the plant input from ``input_step_time``
        (right-continuous, as the command; a stage at a step's end takes the left limit).
    saturation
        Actuator limit: the plant receives ``clip(u, -saturation, saturation)``.
    fault_plant, fault_time
        From ``fault_time`` on, the plant is ``fault_plant`` (same structure and leaf
        shapes, other numbers), e.g. a step change of one coefficient.
    """

    noise_std: Array | None = optional_numeric()
    noise_key: PRNGKeyArray = eqx.field(default_factory=lambda: jax.random.PRNGKey(0))
    input_constant: Array = numeric(0.0)
    input_step: Array = numeric(0.0)
    input_step_time: Array = numeric(float("inf"))
    saturation: Array = numeric(float("inf"))
    fault_plant: AbstractPlant | None = None
    fault_time: Array = numeric(float("inf"))

    def __check_init__(self):
        # concrete values only: traced ones (vmap, grad) are the caller's to check
        checks = (
            ("noise_std", lambda v: np.isfinite(v) & (v >= 0), "must be finite and >= 0"),
            ("input_constant", np.isfinite, "must be finite"),
            ("input_step", np.isfinite, "must be finite"),
            ("input_step_time", lambda v: ~np.isnan(v), "must be a time (inf: never), not NaN"),
            ("saturation", lambda v: v > 0, "must be > 0 (inf: none)"),
            ("fault_time", lambda v: ~np.isnan(v), "must be a time (inf: never), not NaN"),
        )
        for name, test, what in checks:
            v = getattr(self, name)
            if v is None or isinstance(v, jax.core.Tracer):
                continue
            a = np.asarray(v, dtype=float)
            if not np.all(test(a)):
                raise ValueError(f"`{name}` {what}, got {one_line(a.tolist())}.")

    def noise(self, k: Array, dtype) -> Array:
        """The measurement noise held over sample interval ``k``."""
        if self.noise_std is None:
            return jnp.zeros((), dtype)
        key = jax.random.fold_in(self.noise_key, k)
        return jnp.asarray(self.noise_std, dtype) * jax.random.normal(key, (), dtype)

    def plant_input(
        self, t: Array, u: Array, *, left: ArrayLike = False, end: ArrayLike | None = None
    ) -> Array:
        """The input the plant receives: disturbed, then saturated (``left``, ``end``:
        the step's left limit, :func:`~nmp_jax._command.after`)."""
        on = after(t, self.input_step_time, left=left, end=end)
        step = jnp.where(on, self.input_step, 0.0)
        return jnp.clip(u + self.input_constant + step, -self.saturation, self.saturation)

    def active_plant(
        self,
        t: Array,
        plant: AbstractPlant,
        *,
        left: ArrayLike = False,
        end: ArrayLike | None = None,
    ) -> AbstractPlant:
        """The plant in force at time ``t`` (``left``: just before ``t``; ``end``: as in
        :func:`~nmp_jax._command.after`)."""
        if self.fault_plant is None:
            return plant
        on = after(t, self.fault_time, left=left, end=end)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(on, b, a), plant, self.fault_plant)
