"""nmp_jax: a differentiable JAX simulator of the adaptive output-feedback method of
Hovakimyan, Yang and Calise (IEEE CDC 2002) for non-minimum-phase nonlinear plants."""

from ._analysis import adaptation_frequency_response as adaptation_frequency_response
from ._buffer import RingBuffer as RingBuffer
from ._closed_loop import ClosedLoop as ClosedLoop
from ._closed_loop import LoopState as LoopState
from ._closed_loop import Signals as Signals
from ._closed_loop import assemble as assemble
from ._command import Command as Command
from ._compensator import Compensator as Compensator
from ._compensator import augmented_error_matrix as augmented_error_matrix
from ._compensator import design_compensator as design_compensator
from ._design import DesignModel as DesignModel
from ._disturbance import Disturbance as Disturbance
from ._design import LinearController as LinearController
from ._design import ReferenceModel as ReferenceModel
from ._design import reference_model as reference_model
from ._linear import is_hurwitz as is_hurwitz
from ._linear import kalman_gain as kalman_gain
from ._linear import lqr as lqr
from ._linear import observer_gain_scaled_poles as observer_gain_scaled_poles
from ._linear import solve_lyapunov as solve_lyapunov
from ._linear import solve_sylvester as solve_sylvester
from ._linear import transfer_function_to_ss as transfer_function_to_ss
from ._metrics import run_metrics as run_metrics
from ._metrics import tracking_max as tracking_max
from ._metrics import tracking_rms as tracking_rms
from ._network import AdaptiveElement as AdaptiveElement
from ._network import initial_weights as initial_weights
from ._observer import ErrorObserver as ErrorObserver
from ._plant import AbstractPlant as AbstractPlant
from ._plant import CDC2002Plant as CDC2002Plant
from ._plant import LinearNormalFormPlant as LinearNormalFormPlant
from ._scenario import CompensatorConfig as CompensatorConfig
from ._scenario import NetworkConfig as NetworkConfig
from ._scenario import ObserverConfig as ObserverConfig
from ._scenario import Scenario as Scenario
from ._scenario import ScenarioError as ScenarioError
from ._scenario import build as build
from ._scenario import load_scenario as load_scenario
from ._scenario import loads_scenario as loads_scenario
from ._scenario import run as run
from ._scenario import scenario_from_dict as scenario_from_dict
from ._scenario import scenario_to_dict as scenario_to_dict
from ._scenario import scenario_to_toml as scenario_to_toml
from ._scenario import validate as validate
from ._simulate import Result as Result
from ._simulate import RunningMetrics as RunningMetrics
from ._simulate import SimulationConfig as SimulationConfig
from ._simulate import Status as Status
from ._simulate import simulate as simulate
from ._solvers import RK4 as RK4
from ._solvers import SOLVERS as SOLVERS
from ._solvers import make_solver as make_solver

__version__ = "0.1.0"
