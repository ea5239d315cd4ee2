"""The MAVLink edge: sources of (time, message), decoding to `core.Observation`s, tlog files.

    open_source(url, rejects)   tlog path or pymavlink connection string → MessageSource
    Decoder(frame, rejects)     message → Observation (SI, local ENU) or None
    TlogWriter, read_tlog       write and read .tlog files
    encode_adsb_vehicle, encode_global_position_int,
    encode_open_drone_id_basic_id, encode_open_drone_id_location,
    encode_heartbeat, encode_extended_sys_state   MAVLink packets from SI values
"""

from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.source import MessageSource, feed, open_source
from utm_predict.mavlink.tlog import (TlogWriter, encode_adsb_vehicle, encode_extended_sys_state,
                                      encode_global_position_int, encode_heartbeat, encode_open_drone_id_basic_id,
                                      encode_open_drone_id_location, read_tlog)

__all__ = ["Decoder", "MessageSource", "TlogWriter", "encode_adsb_vehicle",
           "encode_extended_sys_state", "encode_global_position_int", "encode_heartbeat",
           "encode_open_drone_id_basic_id", "encode_open_drone_id_location",
           "feed", "open_source", "read_tlog"]
