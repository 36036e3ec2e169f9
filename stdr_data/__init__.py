"""stdr_data: everything that makes or edits STDR datasets (sources, stage truth, writer, annotation)."""

import os as _os

# MuJoCo picks its GL backend once, when first imported, and any submodule may import it (directly or
# through MetaWorld): choose headless EGL here unless the user chose. See stdr_data.render.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] == "egl":
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# Mesa llvmpipe rasterises small images faster on the calling thread than with its worker threads
# (MetaWorld 128x128 on 2 cores: 76 fps with LP_NUM_THREADS=0, 65 fps with Mesa's default), and it
# leaves the other core to the dataset writer. Read by Mesa when the GL context is created.
_os.environ.setdefault("LP_NUM_THREADS", "0")

__version__ = "0.1.0"
