"""muscleik: musculoskeletal inverse kinematics for human leg postures, driving biped leg rigs.

Everything inside the package is SI: metres, radians, newtons, seconds, kilograms.
"""

__version__ = "0.1.0"

import os as _os

# MuJoCo picks its OpenGL backend when first imported; EGL renders offscreen on machines with no
# display (the experiments' posture pictures). A user's own MUJOCO_GL setting wins.
_os.environ.setdefault("MUJOCO_GL", "egl")
