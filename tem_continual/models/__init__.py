"""Environment models: TEM (abstractor + predictor, head + core) and the Oh et al. baseline."""

from tem_continual.models.base import EnvironmentModel
from tem_continual.models.oh import OhArchitecture, OhModel
from tem_continual.models.tem import TEM, Core, Head, TEMArchitecture

__all__ = [
    "TEM",
    "Core",
    "EnvironmentModel",
    "Head",
    "OhArchitecture",
    "OhModel",
    "TEMArchitecture",
]
