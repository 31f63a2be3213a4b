"""The simulators behind `sims.backends.base.Backend`, each imported only when asked for.

drc never draws with MuJoCo's OpenGL (the camera is `sims.camera`'s ray cast), so MuJoCo's
GL context is off unless the environment names one: with `MUJOCO_GL` unset, `import mujoco`
loads GLFW, whose library search starts a Python subprocess per candidate library, in every
worker process (and one cut short by a Ctrl-C prints a traceback)."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")
