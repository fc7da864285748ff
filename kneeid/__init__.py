"""kneeid: differentiable system identification of servo-pneumatic actuator circuits.

The circuit of the knee wear simulator's A/P axis (thesis chapter 4) as equinox modules
simulated with diffrax. Enable float64 at your entry point for identification:
``jax.config.update("jax_enable_x64", True)`` (the CLI does this).
"""

from .circuit import (CONFIGURATIONS, FLOAT32_SETTINGS, SIGNALS, Circuit, Simulation, SolverSettings,
                      TestInputs, make_inputs, simulate_float32, thesis_circuit)
from .cylinder import (Cylinder, HeatTransfer, Vessel, chamber_pressure_rate, thesis_cylinder,
                       thesis_heat_transfer)
from .flow import (DISCHARGE_COEFFICIENTS, FLOW_FUNCTIONS, AbstractDischargeCoefficient,
                   AbstractFlowFunction, ConstantCd, ExtendedFlow, ISO1989Flow, ISO2013Flow,
                   PugiCd, TheoreticalFlow, effective_area, orifice_mass_flow, sonic_conductance)
from .friction import AbstractFriction, StribeckBranch, StribeckFriction, thesis_friction
from .tube import transport_delay, tube_volume
from .recording import Recording, RecordingError, Test, read_recording, write_recording
from .fit import (FitResult, Parametrisation, SparseLM, estimate_initial_states, fit, metrics,
                  simulate_tests)
from .classic import (choked_slope_area, exponential_discharge_area, fit_stribeck, friction_map,
                      initial_friction_from_map)
from .compare import FlowComparison, compare_flow
from .rig import VirtualRig
from .signals import cycles_used, first_cycles
from .valve import PATHS, U_GRID, OrificeTable, Valve, geometric_valve, thesis_valve

__version__ = "0.1.0"
