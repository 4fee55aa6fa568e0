"""Navigation core of KNS: pure numpy, no I/O, no clock reads, no globals.

Conventions (written once, kept everywhere):

Frames
    i  inertial;  e  Earth-fixed (WGS-84 ECEF);  n  local level North-East-Down;
    b  body Forward-Right-Down (MAVLink's FRD);  a  RVS antenna axes (forward, right, down).
Vectors
    ``v_n`` is a vector resolved in frame n; ``omega_ie_n`` is the rate of frame e
    relative to i, resolved in n; ``f_b`` is specific force in b.
Rotations
    ``C_nb`` projects a vector from b to n (``v_n = C_nb @ v_b``); ``q_nb`` is the same
    rotation as a unit quaternion, scalar first ``[w, x, y, z]``.
    Euler angles are ``[roll, pitch, yaw]`` with ``C_nb = Rz(yaw) Ry(pitch) Rx(roll)``.
    A rotation vector ``phi`` gives ``C = exp([phi x])``.
Attitude error
    ``psi_n`` (the paper's Psi) is defined by ``C_nb_est = (I - [psi_n x]) C_nb_true``.
Units
    SI everywhere: metres, seconds, radians, m/s, m/s^2, rad/s. Latitude and longitude in
    radians, ellipsoidal height in metres. Degrees only at the edges (config, logs, tables).
Batches
    Every function takes arrays with any leading batch shape: a single realization is
    ``(3,)``, a Monte Carlo batch is ``(B, 3)``; the last axis (or two) is the vector
    (or matrix).
"""
