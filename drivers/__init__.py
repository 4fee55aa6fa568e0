"""KNS sensor drivers: bytes from a transport -> typed, timestamped samples.

Layout (one module per concern):

- ``samples``      the typed, immutable samples (ImuSample, GnssFix, RadarAltitude,
                   DopplerVelocity, TimeSync): the one interface to the daemon.
- ``counters``     per-source accepted counts and rejections by ``Reason``.
- ``validation``   physical ``Limits`` and the check every codec applies.
- ``codecs``       pure codecs, no I/O and no clock: ``feed(data, t_rx_s) -> list[Sample]``.
    - ``framing``     shared resynchronising deframer for the binary protocols.
    - ``mavlink``     MAVLink 1/2 (pymavlink): SPEC 4.1 message set, signing, source filter.
    - ``ubx``         u-blox NAV-PVT (pyubx2).
    - ``nmea``        GGA, RMC, VTG, GST (pynmeagps), one fix per epoch.
    - ``kns_frames``  the KNS IMU and RVS serial frames (docs/protocols.md).
- ``transports``   asyncio byte transports by URL: ``udp:``, ``udpout:``, ``tcp:``, ``serial:``.
- ``logs``         recorded flight logs (DataFlash ``.bin``, MAVLink ``.tlog``, PX4 ``.ulg``)
                   read into the same samples, plus the logs' GPS and autopilot solution as
                   reference series; the tlog reader feeds its frames through ``mavlink``.

Conventions: SI units, radians; body frame ``b`` FRD, navigation frame NED, RVS antenna
frame ``a`` (x forward, z right); unit and frame in every field name. Times: ``t_device_s``
is the sender's clock, ``t_rx_s`` the injected monotonic receive clock.
"""
