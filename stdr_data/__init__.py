"""stdr_data: everything that makes or edits STDR datasets (sources, stage truth, writer, annotation)."""

import os as _os

# MuJoCo picks its GL backend once, when first imported, and any submodule may import it (directly or
# through MetaWorld): choose headless EGL here unless the user chose. See stdr_data.render.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] == "egl":
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
