"""Constants of the robot bridge protocol, shared by the server (``bridge.py``) and the client
(``bridge_client.py``); docs/rollout.md describes the protocol."""

import logging

PROTOCOL_VERSION = 1
DEFAULT_DEADMAN_S = 0.5
DEFAULT_MAX_FRAME_BYTES = 1 << 20  # what the server accepts from a client (actions are tiny)
DEFAULT_CLIENT_MAX_FRAME_BYTES = 64 << 20  # what a client accepts (observations carry images)
ROLES = ("control", "observe")
CONTROL_TYPES = ("reset", "step", "release")
DEFAULT_SETTLE_S = 3.0  # a stop waits this long for the command inside the driver before answering
MAX_IN_FLIGHT = 8  # queued requests per connection; more close it (overload)
# why the robot is held (a stop's latch; nothing moves while one is set): a client ``stop``
# latches "stop"; the others are named after their cause. Only "estop" survives ``reset``.
LATCHES = ("stop", "estop", "deadman", "disconnect", "bad_action", "out_of_bounds", "driver_error", "internal",
           "shutdown")
log = logging.getLogger("workbench.bridge")

# WebSocket close codes (RFC 6455)
(CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_PROTOCOL, CLOSE_BAD_DATA, CLOSE_POLICY, CLOSE_TOO_BIG, CLOSE_INTERNAL,
 CLOSE_TRY_LATER) = (1000, 1001, 1002, 1007, 1008, 1009, 1011, 1013)
