"""Linear analysis of the plant and of its closed loops (docs/analysis.md): jacfwd
linearisation (plant, sampled-data closed loop), modes, frequency responses and margins, the
differentiable quantities for tuning constraints, step / torque-step / FRF experiments on the
nonlinear rollout, and the study behind ``ups3s analyze``."""

from .linearize import (StateSpace, LoopParts, linearize, linearize_plant, linearize_loop,
                        discretize, plant_trim)
from .modes import (Mode, modes, continuous_poles, locked_valve_modes, locked_leg_stiffness,
                    modes_table)
from .frequency import (frequency_response, reference_response, loop_transfer, loop_at_a_time,
                        classical_margins, closed_loop_matrix, spectral_radius, gain_margin,
                        bandwidth, yaw_damping_ratio, loop_quantities, YAW_BAND_HZ)
from .response import step_metrics, StepMetrics, frf_h1, multisine, fit_impedance

__all__ = ["StateSpace", "LoopParts", "linearize", "linearize_plant", "linearize_loop",
           "discretize", "plant_trim", "Mode", "modes", "continuous_poles",
           "locked_valve_modes", "locked_leg_stiffness", "modes_table", "frequency_response",
           "reference_response", "loop_transfer", "loop_at_a_time", "classical_margins",
           "closed_loop_matrix", "spectral_radius", "gain_margin", "bandwidth",
           "yaw_damping_ratio", "loop_quantities", "YAW_BAND_HZ", "step_metrics",
           "StepMetrics", "frf_h1", "multisine", "fit_impedance"]
