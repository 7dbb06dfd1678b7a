"""The asyncio MAVLink link to the autopilot and the parameter protocol client.

``endpoint``  connection strings and byte transports (TCP, UDP in/out, serial)
``mavlink``   :class:`MavlinkLink`: heartbeat, parsing, vehicle tracking, reconnects (streams
              asked again and measured), commands
``params``    :class:`ParamClient`: PARAM_REQUEST_READ / PARAM_SET with echo check
``statustext`` STATUSTEXT in ASCII, 50 characters a piece, split between words
``signing``   MAVLink 2 signing: key from a passphrase, timestamps, the checking parser
``errors``    :class:`LinkError`, :class:`LinkTimeout`
"""

from companion.link.endpoint import Endpoint, EndpointError, parse_endpoint
from companion.link.errors import LinkError, LinkTimeout
from companion.link.mavlink import LinkStats, MavlinkLink, Subscription, mavlink
from companion.link.params import ParamClient, SetResult

__all__ = ["Endpoint", "EndpointError", "LinkError", "LinkStats", "LinkTimeout", "MavlinkLink",
           "ParamClient", "SetResult", "Subscription", "mavlink", "parse_endpoint"]
