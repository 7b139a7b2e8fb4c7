"""Everything MAVLink: the link to the autopilot, message encoding, attitude, the tlog."""

from mavlink_bridge.bridge import MavlinkBridge
from mavlink_bridge.config import MavlinkConfigError, MavlinkParams
from mavlink_bridge.offline import OfflineRecorder

__all__ = ["MavlinkBridge", "MavlinkConfigError", "MavlinkParams", "OfflineRecorder"]
