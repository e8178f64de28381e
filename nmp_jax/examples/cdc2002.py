"""Section 5 of the paper, as a scenario: plant (27), model (28), controller (30).

The numbers not given by the paper are the documented defaults of
:class:`nmp_jax.Scenario` (and of ``cdc2002.toml`` beside this file).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .._scenario import Scenario, load_scenario


def toml_path() -> Path:
    """The example as a TOML file (every key spelled out)."""
    return Path(str(resources.files(__package__).joinpath("cdc2002.toml")))


def scenario() -> Scenario:
    """The paper's example, read from :func:`toml_path`."""
    return load_scenario(toml_path())
