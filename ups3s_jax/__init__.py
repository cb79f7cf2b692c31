"""ups3s_jax: differentiable JAX model of the hydraulic 3UPS/S wave-compensation platform."""

# before anything can start JAX's backend: the XLA:CPU loop setting (see ups3s_jax/runtime.py)
from .runtime import configure_xla as _configure_xla, xla_status

_configure_xla()

from .params import Params, default_params, validate_params, piston_areas, home_attitude
from .kinematics import (rotation_matrix, angular_velocity_map, attitude_rate, leg_geometry,
                         leg_lengths, leg_jacobian, home_leg_lengths, min_leg_length,
                         actuator_displacement, forward_kinematics, stroke_excess, check_stroke)
from .dynamics import (body_jacobians, mass_matrix, bias_forces, generalized_active_force,
                       generalized_inertia_force, mapping_matrix, inverse_dynamics,
                       forward_dynamics, kinetic_energy, potential_energy)

__version__ = "0.1.0"
from .plant import PlantConfig, PlantState, initial_state, plant_rhs
from .references import (Reference, paper_motion, sine_motion, chirp_motion, smoothed_step,
                         sea_state_motion, leg_reference, check_reference)
from .sensors import SensorConfig, validate_sensors
from .rollout import RolloutConfig, Trajectory, reference_samples, run_closed_loop
from .simulation import simulate, control_times, check_conditioning
from .conditioning import ConditioningCheck
from .trajectory_io import load_trajectory, read_provenance, save_trajectory, trajectory_to_csv
from .metrics import (comprehensive_error, command_speed, attitude_error, error_summary,
                      error_report, binned_error_vs_speed, smooth_comprehensive_error)
from . import control, hydraulics
from . import analysis
from .analysis import linearize
