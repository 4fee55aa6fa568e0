"""Truth sensor error models of the simulation bench (the simulator's truth, not the
filter's beliefs): IMU, GNSS receiver, RVS and the autopilot's attitude, each for a batch
of realizations."""
from .ahrs import AhrsErrorConfig, AhrsErrorModel
from .common import epochs
from .gnss import GnssBatch, GnssErrorConfig, GnssErrorModel, shaping_filter_matrices
from .imu import ImuErrorConfig, ImuErrorModel, TriadErrors
from .rvs import FlatTerrain, RvsBatch, RvsErrorConfig, RvsErrorModel, Terrain

__all__ = [
    "AhrsErrorConfig", "AhrsErrorModel",
    "epochs",
    "GnssBatch", "GnssErrorConfig", "GnssErrorModel", "shaping_filter_matrices",
    "ImuErrorConfig", "ImuErrorModel", "TriadErrors",
    "FlatTerrain", "RvsBatch", "RvsErrorConfig", "RvsErrorModel", "Terrain",
]
