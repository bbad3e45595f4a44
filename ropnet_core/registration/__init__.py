"""Registration of real clouds with ROPNet, one module per stage.

``Registrar(config).register(source, target)`` returns a :class:`Registration`; see
:mod:`ropnet_core.registration.registrar` for the stages and
:mod:`ropnet_core.registration.config` for the configuration sections.
"""

from __future__ import annotations

from ropnet_core.preprocess import PreparedCloud
from ropnet_core.registration.config import (
    FeaturesConfig,
    NetworkConfig,
    NetworkTurnsConfig,
    OverlapConfig,
    PreparationConfig,
    RefineConfig,
    RegistrarConfig,
    StartsConfig,
    ValidationConfig,
    config_from_dotted,
    field_paths,
    replace_dotted,
)
from ropnet_core.registration.network import native_bf16
from ropnet_core.registration.registrar import Registrar
from ropnet_core.registration.result import (
    CandidateTrace,
    Registration,
    StageTrace,
    format_trace,
)
from ropnet_core.registration.rigid import RIGID_TOL, project_to_rotation, rigidity_error

__all__ = [
    'RIGID_TOL',
    'CandidateTrace',
    'FeaturesConfig',
    'NetworkConfig',
    'NetworkTurnsConfig',
    'OverlapConfig',
    'PreparationConfig',
    'PreparedCloud',
    'RefineConfig',
    'Registrar',
    'RegistrarConfig',
    'Registration',
    'StageTrace',
    'StartsConfig',
    'ValidationConfig',
    'config_from_dotted',
    'field_paths',
    'format_trace',
    'native_bf16',
    'project_to_rotation',
    'replace_dotted',
    'rigidity_error',
]
