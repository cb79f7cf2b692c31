"""ups3s_jax: differentiable JAX model of the hydraulic 3UPS/S wave-compensation platform."""

from .params import Params, default_params, validate_params, piston_areas, home_attitude
from .kinematics import (rotation_matrix, angular_velocity_map, attitude_rate, leg_geometry,
                         leg_lengths, leg_jacobian, home_leg_lengths, min_leg_length,
                         actuator_displacement, forward_kinematics, stroke_excess, check_stroke)
from .dynamics import (body_jacobians, mass_matrix, bias_forces, generalized_active_force,
                       generalized_inertia_force, mapping_matrix, inverse_dynamics,
                       forward_dynamics, kinetic_energy, potential_energy)

__version__ = "0.1.0"
