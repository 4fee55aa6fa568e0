"""Mechanization speed: steps per second for one stream and for a batch of 1000
realizations (each step of the batch advances all 1000). Prints one JSON object."""
import json
import time

import numpy as np

from kns_service.nav.strapdown import NavState, Strapdown
from sim_link.scenario import load_scenario


def _rate(sd, dth, dv, reps):
    t0 = time.perf_counter()
    for k in range(reps):
        sd.step(dth[k], dv[k], 0.01)
    return reps / (time.perf_counter() - t0)


def main():
    tr = load_scenario("paper-gnss").trajectory.build()
    t, dth, dv = tr.imu_increments(100.0, t_end_s=60.0)
    st = tr.state_at(t[:1])
    one = NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0], st.q_nb[0])
    single = _rate(Strapdown(one), dth, dv, 3000)
    B = 1000
    noise = np.random.default_rng(0).normal(scale=1e-6, size=(1000, B, 3))
    batch = _rate(Strapdown(NavState.broadcast(one, B)), dth[:1000, None] + noise,
                  dv[:1000, None] + noise, 1000)
    print(json.dumps({
        "benchmark": "mechanization",
        "single_stream_steps_per_s": round(single),
        "batch_size": B,
        "batch_steps_per_s": round(batch),
        "batch_realization_steps_per_s": round(batch * B),
        "batch_cost_vs_single_step": round(single / batch, 2),
    }))


if __name__ == "__main__":
    main()
