"""Linear analysis of the plant and of its closed loops (docs/analysis.md)."""

from .linearize import (StateSpace, LoopParts, linearize, linearize_plant, linearize_loop,
                        discretize, plant_trim)
from .modes import (Mode, modes, continuous_poles, locked_valve_modes, locked_leg_stiffness,
                    modes_table)
from .frequency import (frequency_response, reference_response, loop_transfer, loop_at_a_time,
                        classical_margins, closed_loop_matrix, spectral_radius, gain_margin,
                        bandwidth, yaw_damping_ratio, YAW_BAND_HZ)
