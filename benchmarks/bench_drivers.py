"""Driver benchmark: decode throughput and memory per buffered sample, printed as one JSON object.

Throughput: frames/s decoding a recorded stream fed in 1024-byte chunks (a typical UDP
datagram or serial read), best of 3. Memory: tracemalloc bytes per ImuSample held in a
list of 100 000 (the sample, its vector tuples, their distinct floats as a decoder makes
them, and the list slot).
"""

from __future__ import annotations

import json
import platform
import time
import tracemalloc

from drivers.codecs.kns_frames import KnsFrameCodec, pack_imu_frame
from drivers.codecs.mavlink import MavlinkCodec, MavlinkEncoder
from drivers.samples import ImuSample

N_FRAMES = 20_000
N_SAMPLES = 100_000
CHUNK = 1024


def kns_imu_stream(n: int) -> bytes:
    """``n`` KNS IMU frames at 1 kHz."""
    return b"".join(
        pack_imu_frame(
            counter=k,
            t_device_us=1000 * k,
            dtheta_b_rad=(1e-6 * (k % 97), -2e-6, 3e-6),
            dv_b_mps=(1e-4, 2e-4 * (k % 13), -9.80665e-3),
            interval_us=1000,
        )
        for k in range(n)
    )


def highres_imu_stream(n: int) -> bytes:
    """``n`` MAVLink 2 HIGHRES_IMU frames at 1 kHz."""
    enc = MavlinkEncoder(1, 1)
    mav = enc.mav
    return b"".join(
        enc.pack(mav.highres_imu_encode(1000 * k, 0.1, -0.2 * (k % 7), -9.8, 0.01, 0.02, -0.03 * (k % 5),
                                        0, 0, 0, 0, 0, 0, 0, 0x3F))
        for k in range(n)
    )


def frames_per_s(make_codec, stream: bytes, n: int) -> float:
    """Best-of-3 decode rate of ``stream`` (``n`` frames) in CHUNK-byte pieces."""
    best = float("inf")
    for _ in range(3):
        codec = make_codec()
        t0 = time.perf_counter()
        decoded = sum(len(codec.feed(stream[i : i + CHUNK], 0.0)) for i in range(0, len(stream), CHUNK))
        best = min(best, time.perf_counter() - t0)
        assert decoded == n
    return n / best


def bytes_per_sample(kind: str) -> float:
    """tracemalloc bytes per ImuSample of ``kind`` ("increments" or "rates") held in a list of N_SAMPLES."""
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    samples = []
    for k in range(N_SAMPLES):
        t = k * 1e-3
        v1, v2 = (1e-6 * t, -2e-6 * t, 3e-6 + t), (1e-4 * t, 2e-4 * t, -9.8e-3 + t)
        if kind == "increments":
            samples.append(ImuSample(t_device_s=t, t_rx_s=t + 1e-4, source="imu/KNS_IMU", dtheta_b_rad=v1,
                                     dv_b_mps=v2, dt_s=1e-3 + 1e-12 * k))
        else:
            samples.append(ImuSample(t_device_s=t, t_rx_s=t + 1e-4, source="fc/HIGHRES_IMU:0", omega_b_radps=v1,
                                     f_b_mps2=v2, dt_s=1e-3 + 1e-12 * k))
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return (after - before) / len(samples)


def main() -> None:
    kns, mav = kns_imu_stream(N_FRAMES), highres_imu_stream(N_FRAMES)
    print(
        json.dumps(
            {
                "benchmark": "drivers",
                "python": platform.python_version(),
                "chunk_bytes": CHUNK,
                "decode_frames_per_s": {
                    "mavlink_highres_imu": round(frames_per_s(lambda: MavlinkCodec("fc"), mav, N_FRAMES)),
                    "kns_imu": round(frames_per_s(lambda: KnsFrameCodec("imu"), kns, N_FRAMES)),
                },
                "bytes_per_buffered_sample": {
                    "imu_sample_increments": round(bytes_per_sample("increments"), 1),
                    "imu_sample_rates": round(bytes_per_sample("rates"), 1),
                },
            }
        )
    )


if __name__ == "__main__":
    main()
