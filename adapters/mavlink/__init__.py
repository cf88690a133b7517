"""MAVLink through pymavlink: encoding, decoding, framing, tlog files and UDP/TCP links."""
