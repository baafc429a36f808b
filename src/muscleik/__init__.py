"""muscleik: musculoskeletal inverse kinematics for human leg postures, driving biped leg rigs.

Everything inside the package is SI: metres, radians, newtons, seconds, kilograms.
"""

__version__ = "0.1.0"
