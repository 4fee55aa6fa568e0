"""One simulated flight as a time-ordered stream of typed samples (drivers.samples), the
way the devices would deliver them: what the emulator sends and what the fusion tests
feed. Truth and sensor errors come from the scenario; one realization."""
from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from drivers.samples import AttitudeReference, DopplerVelocity, GnssFix, ImuSample, RadarAltitude

from .scenario import Scenario
from .sensors import AhrsErrorConfig, AhrsErrorModel, GnssErrorModel, ImuErrorModel, RvsErrorModel

CHUNK_S = 10.0


@dataclass
class SimulatedFlight:
    """Truth and sensor models of one realization, and the samples they produce."""

    scenario: Scenario
    seed: int = 1
    imu_rate_hz: float | None = None
    rvs: bool = True
    traj: object = None          # a truth with state_at/increments_over (default: the plan's)
    ahrs: AhrsErrorConfig | None = None     # the autopilot's attitude (ATTITUDE) too

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        if self.traj is None:
            self.traj = self.scenario.trajectory.build()
        self.rate_hz = self.imu_rate_hz or self.scenario.timeline.imu_rate_hz
        self.imu = ImuErrorModel(self.scenario.imu, 1, rng)
        self.gnss = GnssErrorModel(self.scenario.gnss, 1, rng)
        self.rvs_model = RvsErrorModel(self.scenario.rvs, 1, rng)
        # its own generator: the other models' draws stay those of a flight without it
        self.ahrs_model = (None if self.ahrs is None else
                           AhrsErrorModel(self.ahrs, 1, np.random.default_rng((self.seed, 1))))

    def gnss_available(self, t_s: float) -> bool:
        """Scenario timeline: GNSS on, not lost, not in a scripted outage."""
        tl = self.scenario.timeline
        if t_s < tl.gnss_on_s or (tl.gnss_lost_s is not None and t_s >= tl.gnss_lost_s):
            return False
        return not any(o.start_s <= t_s < o.start_s + o.duration_s for o in tl.gnss_outage)

    def _imu(self, source: str):
        dt = 1.0 / self.rate_hz
        n = int(round(self.traj.duration_s * self.rate_hz))
        step = int(CHUNK_S * self.rate_hz)
        for k0 in range(0, n, step):
            k1 = min(k0 + step, n)
            t = np.arange(k0, k1 + 1) / self.rate_hz
            dth, dv = self.imu.corrupt(*self.traj.increments_over(t), dt)
            for i in range(k1 - k0):
                t_s = t[i + 1]
                yield t_s, ImuSample(t_device_s=t_s, t_rx_s=t_s, source=source,
                                     dtheta_b_rad=tuple(dth[i, 0]), dv_b_mps=tuple(dv[i, 0]),
                                     dt_s=dt)

    def _gnss(self, source: str):
        rate = self.scenario.gnss.rate_hz
        t_all = np.arange(1, int(self.traj.duration_s * rate) + 1) / rate
        gb = self.gnss.measure(self.traj, t_all, self.scenario.timeline.gnss_threat)
        for j, t_s in enumerate(t_all):
            if not self.gnss_available(t_s):
                continue
            yield t_s, GnssFix(
                t_device_s=t_s, t_rx_s=t_s, source=source, valid=bool(gb.valid[j, 0]),
                lat_rad=float(gb.lat_rad[j, 0]), lon_rad=float(gb.lon_rad[j, 0]),
                h_m=float(gb.h_m[j, 0]), v_ned_mps=tuple(map(float, gb.v_n_mps[j, 0])),
                sigma_h_m=float(gb.sigma_h_m[j, 0]), sigma_v_m=float(gb.sigma_v_m[j, 0]),
                sigma_vel_mps=float(gb.sigma_vel_mps[j, 0]), fix_type=3, num_sats=12,
                ready=True, t_valid_s=t_s)

    def _rvs(self, source: str):
        rate = self.scenario.rvs.rate_hz
        t_all = np.arange(1, int(self.traj.duration_s * rate) + 1) / rate
        rb = self.rvs_model.measure(self.traj, t_all)
        for j, t_s in enumerate(t_all):
            ok = bool(rb.valid[j, 0])
            yield t_s, RadarAltitude(t_device_s=t_s, t_rx_s=t_s, source=source + "/alt",
                                     valid=ok, height_m=float(rb.height_m[j, 0]))
            yield t_s, DopplerVelocity(t_device_s=t_s, t_rx_s=t_s, source=source + "/vel",
                                       valid=ok, vx_a_mps=float(rb.vx_a_mps[j, 0]),
                                       vz_a_mps=float(rb.vz_a_mps[j, 0]),
                                       quality=255 if ok else 0)

    def _attitude(self, source: str):
        rate = self.ahrs.rate_hz
        t_all = np.arange(1, int(self.traj.duration_s * rate) + 1) / rate
        for k0 in range(0, t_all.size, int(CHUNK_S * rate)):
            t = t_all[k0:k0 + int(CHUNK_S * rate)]
            euler = self.ahrs_model.measure(self.traj, t)
            for t_s, (roll, pitch, yaw) in zip(t, euler[:, 0]):
                yield t_s, AttitudeReference(t_device_s=t_s, t_rx_s=t_s, source=source,
                                             roll_rad=float(roll), pitch_rad=float(pitch),
                                             yaw_rad=float(yaw))

    def samples(self):
        """(t_valid_s, sample) for all devices, merged in time order."""
        streams = [self._imu("sim/imu"), self._gnss("sim/gnss")]
        if self.rvs:
            streams.append(self._rvs("sim/rvs"))
        if self.ahrs is not None:
            streams.append(self._attitude("sim/ahrs"))
        return heapq.merge(*streams, key=lambda ts: ts[0])
