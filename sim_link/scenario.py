"""Scenarios: a truth trajectory, the sensors' truth error models and the timeline of
aiding (GNSS on, GNSS lost, outages), loaded from ``config/scenarios/NAME.toml`` (shipped as
package data) or any TOML file."""
from __future__ import annotations

from dataclasses import dataclass
from kns_service.configschema import build_file, param, shipped_names, shipped_or_path

from .sensors import GnssErrorConfig, ImuErrorConfig, RvsErrorConfig
from .trajectory import TrajectoryConfig

@dataclass(frozen=True)
class Outage:
    """A window without GNSS."""

    start_s: float = param(min=0.0, unit="s")
    duration_s: float = param(min=0.0, unit="s")


@dataclass(frozen=True)
class GnssFault:
    """A scripted GNSS position offset (a jump, spoofing-like) added to every realization."""

    start_s: float = param(min=0.0, unit="s")
    duration_s: float = param(min=0.0, unit="s")
    pos_offset_ned_m: tuple[float, float, float] = param((0.0, 0.0, 0.0), unit="m")


@dataclass(frozen=True)
class Timeline:
    """When each aiding source is available, in seconds from the start of the trajectory."""

    imu_rate_hz: float = param(100.0, min=10.0, max=2000.0, unit="Hz")
    gnss_on_s: float = param(150.0, min=0.0, unit="s", doc="GNSS integration switches on")
    gnss_lost_s: float | None = param(None, min=0.0, unit="s", doc="GNSS lost for good")
    gnss_outage: tuple[Outage, ...] = param(default_factory=tuple)
    rvs_on_s: float | None = param(None, min=0.0, unit="s", doc="RVS available from")
    gnss_fault: tuple[GnssFault, ...] = param(default_factory=tuple)


@dataclass(frozen=True)
class InitialErrors:
    """How the INS is initialised in the simulated flight (truth of the initial errors)."""

    pos_h_sigma_m: float = param(160.0, min=0.0, unit="m", doc="start point, per N/E axis")
    pos_v_sigma_m: float = param(30.0, min=0.0, unit="m", doc="start height")
    heading_source: str = param("config", choices=("config", "gyrocompass"))
    heading_sigma_deg: float = param(2.0, min=0.0, max=30.0, unit="deg",
                                     doc="error of a configured heading")
    alignment_s: float = param(60.0, min=1.0, max=3600.0, unit="s",
                               doc="stationary levelling (and gyrocompassing) window")


@dataclass(frozen=True)
class Scenario:
    """A complete simulated flight."""

    name: str = param()
    description: str = param("")
    daemon_config: str = param("loopback", doc="the daemon configuration kns demo flies it "
                                               "with: a shipped name or a TOML file")
    trajectory: TrajectoryConfig = param(default_factory=TrajectoryConfig)
    timeline: Timeline = param(default_factory=Timeline)
    initial: InitialErrors = param(default_factory=InitialErrors)
    imu: ImuErrorConfig = param(default_factory=ImuErrorConfig)
    gnss: GnssErrorConfig = param(default_factory=GnssErrorConfig)
    rvs: RvsErrorConfig = param(default_factory=RvsErrorConfig)


def scenario_names() -> list[str]:
    """Names of the scenarios shipped in config/scenarios."""
    return shipped_names("scenarios")


def load_scenario(name_or_path: str) -> Scenario:
    """A scenario by shipped name (``paper-gnss``) or by TOML file path."""
    return build_file(Scenario, shipped_or_path(name_or_path, "scenarios", "scenario"))
