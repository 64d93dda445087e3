"""Controllers, one registry keyed by ``name`` (see :mod:`.base` for the contract).

    >>> from anc_core import controllers, pathsets
    >>> ctrl = controllers.make('c_fxlms', controllers.ControllerConfig(L=160),
    ...                         pathsets.builtin('freefield'))
    >>> u = ctrl.drive(x_frame)      # (R, N) -> (K, N)
    >>> ctrl.adapt(e_frame)          # (K, N)
"""

from ..wiener import WienerSolution, autocorr, wiener_solution
from . import decoupled, deep_manc, fxlms, nonlinear  # noqa: F401  (register every controller)
from .base import (
                   REGISTRY,
                   Controller,
                   ControllerConfig,
                   ControllerContext,
                   ControllerError,
                   available,
                   default_output_limit,
                   make,
                   reference_level,
                   required_drive_rms,
)

__all__ = ['REGISTRY', 'Controller', 'ControllerConfig', 'ControllerContext',
           'ControllerError', 'WienerSolution', 'autocorr', 'available',
           'default_output_limit', 'make', 'reference_level', 'required_drive_rms',
           'wiener_solution']
