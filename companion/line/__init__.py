"""The patterned line (seed 000): its geometry (section IV) and its rate (section V)."""

from companion.line.features import LineDetector, LineParams
from companion.line.rate import LineRateEstimator, RateParams

__all__ = ["LineDetector", "LineParams", "LineRateEstimator", "RateParams"]
