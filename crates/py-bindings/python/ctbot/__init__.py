"""Analysis scripts for the open-source 7-axis CT-bore needle robot.

numpy in, numpy out (float64, SI units: m, rad, s). Every error raised by this package
is a :class:`CtbotError`; bad shapes, dtypes and non-finite inputs raise
:class:`InvalidInputError` before anything is computed.

>>> import numpy as np, ctbot
>>> model = ctbot.Model()
>>> model.fk(np.zeros(7))[:3, 3]          # needle tip at q = 0
array([-0.0557,  0.    ,  0.3024])
>>> scene = ctbot.Scene()                   # bore, table and the MIRD phantom
>>> scene.check(np.zeros(7)) is None        # q = 0 is collision-free
True

See docs/PYTHON.md for the collision scene, the workspace analysis and the URDF export,
and docs/SWEEPS.md for design and placement sweeps (``ctbot.sweep``, local or on Ray).
"""

from ._ctbot import (
    CollisionError,
    Controller,
    CtbotError,
    IkResult,
    ImagingError,
    InvalidInputError,
    LinkError,
    Log,
    LogChannel,
    LogError,
    Model,
    ModelError,
    OptionError,
    Scene,
    TeleopStep,
    TeleopStepResult,
    load_ct,
    plan,
    register_points,
    segment,
    write_synthetic_ct,
    WorkspaceResult,
    experiment,
    read_log,
    workspace,
)

__all__ = [
    "CollisionError",
    "Controller",
    "LinkError",
    "CtbotError",
    "IkResult",
    "ImagingError",
    "InvalidInputError",
    "Log",
    "LogChannel",
    "LogError",
    "Model",
    "ModelError",
    "OptionError",
    "Scene",
    "TeleopStep",
    "TeleopStepResult",
    "WorkspaceResult",
    "experiment",
    "read_log",
    "workspace",
    "load_ct",
    "plan",
    "register_points",
    "segment",
    "write_synthetic_ct",
]
