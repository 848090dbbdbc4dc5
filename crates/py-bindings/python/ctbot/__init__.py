"""Analysis scripts for the open-source 7-axis CT-bore needle robot.

numpy in, numpy out (float64, SI units: m, rad, s). Every error raised by this package
is a :class:`CtbotError`; bad shapes, dtypes and non-finite inputs raise
:class:`InvalidInputError` before anything is computed.

>>> import numpy as np, ctbot
>>> model = ctbot.Model()
>>> model.fk(np.zeros(7))[:3, 3]          # needle tip at q = 0
array([-0.0557,  0.    ,  0.3024])
"""

from ._ctbot import (
    Controller,
    CtbotError,
    IkResult,
    InvalidInputError,
    LinkError,
    Log,
    LogChannel,
    LogError,
    Model,
    ModelError,
    read_log,
)

__all__ = [
    "Controller",
    "LinkError",
    "CtbotError",
    "IkResult",
    "InvalidInputError",
    "Log",
    "LogChannel",
    "LogError",
    "Model",
    "ModelError",
    "read_log",
]
