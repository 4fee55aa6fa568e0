"""The bad inputs of every ``kns`` command, in one place: ``test_cli_errors.py`` runs each
through the real entry point, and ``docs/cli_errors.md`` is the table they produce, so
the two cannot drift. After a message changes, regenerate the table:

    .venv/bin/python tests/cli/cli_cases.py --write

Each case runs in a folder of its own holding the files it names (real files: bad TOML,
random bytes, a cut-off recording written by the real recorder, the first 20 kB of a
real log); paths under ``../shared/data/logs`` are the shared real logs.
"""
from __future__ import annotations

import json
import random
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LOGS = ROOT.parent / "shared" / "data" / "logs"
LOG_344 = LOGS / "arducopter-3.4.4-log0036.bin"
DOCS = ROOT / "docs" / "cli_errors.md"
SHARED = "../shared/data/logs"            # how the table writes LOGS

FC = '[[input]]\nname = "fc"\nurl = "udp:127.0.0.1:14550"\nfc = true\n'


def _random(n: int) -> bytes:
    return random.Random(15).randbytes(n)


def _cut_recording(folder: Path) -> bytes:
    """The first 40 bytes of a recording the real recorder wrote: its SESSION record cut."""
    from kns_service.config import RecorderConfig
    from kns_service.recorder import Recorder
    rec = Recorder(RecorderConfig(enabled=True, path=str(folder / "recordings")), ["fc"],
                   config_text=FC, wall_clock=lambda: 1.7e9)
    rec.open()
    rec.input("fc", 1.0, b"\xfd" * 40)
    rec.close()
    return rec.path.read_bytes()[:40]


@dataclass(frozen=True)
class Case:
    what: str                          # the bad input, in words
    argv: tuple[str, ...]              # after `kns`; {logs} is the shared logs folder
    names: tuple[str, ...]             # the one line must contain each: the thing at fault
    files: dict = field(default_factory=dict)   # name -> bytes, or folder -> bytes
    shared: bool = False               # needs ../shared/data/logs

    @property
    def id(self) -> str:
        return re.sub(r"[^a-z0-9]+", "-", self.what.lower()).strip("-")

    def command(self) -> str:
        return " ".join(["kns", *(a.replace("{logs}", SHARED) for a in self.argv)])


MC = ("montecarlo", "--scenario", "paper-gnss", "--out", "out")
EMU = ("emulate", "--scenario", "paper-rvs")

CASES = [
    # --- check-config (and run: the same load) ---
    Case("config file not UTF-8", ("check-config", "latin1.toml"), ("latin1.toml", "UTF-8"),
         {"latin1.toml": b"# r\xe9glages\n" + FC.encode()}),
    Case("config file not TOML", ("check-config", "notes.toml"), ("notes.toml", "TOML"),
         {"notes.toml": b"this is not a configuration\n"}),
    Case("config with a TOML syntax error", ("check-config", "x.toml"), ("x.toml", "line 1"),
         {"x.toml": b'[[input]\nname = "fc"\n'}),
    Case("empty config", ("check-config", "empty.toml"), ("empty.toml", "at least one [[input]] table"),
         {"empty.toml": b""}),
    Case("config file missing", ("check-config", "nothere.toml"), ("nothere.toml", "cannot read")),
    Case("unknown key", ("check-config", "typo.toml"), ("typo.toml", "'output.odometr_rate_hz'"),
         {"typo.toml": (FC + "[output]\nodometr_rate_hz = 30\n").encode()}),
    Case("two inputs on one UDP port", ("check-config", "dup.toml"), ("dup.toml", "'input[1].url'"),
         {"dup.toml": (FC + '[[input]]\nname = "imu"\nurl = "udp:localhost:14550"\n').encode()}),
    Case("host name that does not resolve", ("check-config", "host.toml"),
         ("host.toml", "'input[1].url'", "'not a host'"),
         {"host.toml": (FC + '[[input]]\nname = "imu"\nurl = "udp:not a host:14560"\n'
                        'protocol = "kns-frames"\n').encode()}),
    Case("one serial device in two inputs", ("check-config", "serial.toml"),
         ("serial.toml", "'input[2].url'", "/dev/ttyUSB0"),
         {"serial.toml": (FC + '[[input]]\nname = "gps"\nurl = "serial:/dev/ttyUSB0:115200"\n'
                          'protocol = "ubx"\n[[input]]\nname = "nmea"\n'
                          'url = "serial:/dev/ttyUSB0:9600"\nprotocol = "nmea"\n').encode()}),
    Case("unknown IMU profile", ("check-config", "profile.toml"),
         ("profile.toml", "'fusion.imu_profile'", "'mems'"),
         {"profile.toml": (FC + '[fusion]\nimu_profile = "mems"\n').encode()}),
    Case("kns run: two inputs on one UDP port", ("run", "--config", "dup.toml"),
         ("dup.toml", "'input[1].url'"),
         {"dup.toml": (FC + '[[input]]\nname = "imu"\nurl = "udp:127.0.0.1:14550"\n').encode()}),
    Case("kns run: empty config", ("run", "--config", "empty.toml"), ("empty.toml", "[[input]]"),
         {"empty.toml": b""}),
    Case("kns run: stats file in a file", ("run", "--config", "loopback", "--stats", "/dev/null/s.json"),
         ("--stats", "/dev/null")),
    # --- montecarlo ---
    Case("negative run count", (*MC, "--runs", "-5"), ("--runs", "'-5'")),
    Case("zero runs", (*MC, "--runs", "0"), ("--runs", "'0'")),
    Case("run count beyond any machine", (*MC, "--runs", "99999999999999999999"), ("--runs",)),
    Case("negative seed", (*MC, "--seed", "-1"), ("--seed", "'-1'")),
    Case("seed beyond numpy's range", (*MC, "--seed", "4294967296"), ("--seed",)),
    Case("zero workers", (*MC, "--workers", "0"), ("--workers", "'0'")),
    Case("negative workers", (*MC, "--workers", "-3"), ("--workers", "'-3'")),
    Case("output folder that cannot be created",
         ("montecarlo", "--scenario", "paper-gnss", "--out", "/dev/null/x"), ("--out", "/dev/null")),
    Case("output folder that is a file",
         ("montecarlo", "--scenario", "paper-gnss", "--out", "table.json"), ("--out", "table.json"),
         {"table.json": b"{}"}),
    Case("scenario file of random bytes", ("montecarlo", "--scenario", "random.dat", "--out", "out"),
         ("--scenario", "random.dat"), {"random.dat": _random(4096)}),
    Case("unknown scenario name", ("montecarlo", "--scenario", "paper-gps", "--out", "out"),
         ("--scenario", "'paper-gps'")),
    Case("scenario with a bad key", ("montecarlo", "--scenario", "bad.toml", "--out", "out"),
         ("bad.toml", "'trajectory.speed_mps'"),
         {"bad.toml": b'name = "bad"\n[trajectory]\nspeed_mps = "fast"\n'}),
    Case("multirotor scenario in the bench", ("montecarlo", "--scenario", "multirotor", "--out", "out"),
         ("'multirotor'", "rotor-drag")),
    # --- emulate / demo ---
    Case("zero speedup", (*EMU, "--speedup", "0"), ("--speedup", "'0'")),
    Case("negative speedup", (*EMU, "--speedup", "-1"), ("--speedup", "'-1'")),
    Case("speedup not a number", (*EMU, "--speedup", "nan"), ("--speedup", "'nan'")),
    Case("speedup beyond the emulator's clocks", (*EMU, "--speedup", "1e9"), ("--speedup", "'1e9'")),
    Case("bind address without a port", (*EMU, "--bind", "localhost"), ("--bind", "'localhost'")),
    Case("target that is not a link URL", (*EMU, "--target", "http://fc"), ("--target", "'http://fc'")),
    Case("refusing an unknown message", (*EMU, "--refuse", "DISTANCE"), ("--refuse", "'DISTANCE'")),
    Case("unknown daemon configuration", ("demo", "--config", "loopback-quad"), ("--config", "'loopback-quad'")),
    Case("missing scenario file", ("demo", "--scenario", "mine.toml"), ("--scenario", "mine.toml")),
    Case("infinite speedup", ("demo", "--speedup", "inf"), ("--speedup", "'inf'")),
    # --- replay ---
    Case("empty log", ("replay", "empty.bin", "--out", "out"), ("empty.bin", "empty file"),
         {"empty.bin": b""}),
    Case("first 20 kB of a real log", ("replay", "head.bin", "--out", "out"), ("head.bin", "no GNSS"),
         {"head.bin": lambda folder: LOG_344.read_bytes()[:20000]}, shared=True),
    Case("real log without GNSS", ("replay", "{logs}/px4-sample-no-gnss.ulg", "--out", "out"),
         ("px4-sample-no-gnss.ulg", "no GNSS"), shared=True),
    Case("log of random bytes", ("replay", "random.bin", "--out", "out"), ("random.bin", "no IMU"),
         {"random.bin": _random(30000)}),
    Case("ULog of random bytes", ("replay", "random.ulg", "--out", "out"), ("random.ulg", "ULog"),
         {"random.ulg": _random(30000)}),
    Case("recording of random bytes", ("replay", "random.knsrec", "--out", "out"),
         ("random.knsrec", "not a KNS recording"), {"random.knsrec": _random(3000)}),
    Case("recording cut inside its header", ("replay", "cut.knsrec", "--out", "out"),
         ("cut.knsrec", "SESSION"), {"cut.knsrec": _cut_recording}),
    Case("not a log", ("replay", "flight.csv", "--out", "out"), ("flight.csv", "not a flight log"),
         {"flight.csv": b"t_s,lat_deg\n"}),
    Case("log missing", ("replay", "nothere.bin", "--out", "out"), ("nothere.bin", "no such file")),
    Case("unknown IMU profile name", ("replay", "x.bin", "--profile", "mems", "--out", "out"),
         ("--profile", "'mems'")),
    Case("both profile and config", ("replay", "x.bin", "--profile", "tactical", "--config", "loopback",
                                     "--out", "out"), ("--config", "--profile")),
    Case("GNSS outage not START:DURATION", ("replay", "x.bin", "--gnss-outage", "60-30", "--out", "out"),
         ("--gnss-outage", "'60-30'")),
    Case("window ending before it starts", ("replay", "x.bin", "--window", "50:10", "--out", "out"),
         ("--window", "'50:10'")),
    Case("replay output folder that cannot be created", ("replay", "x.bin", "--out", "/dev/null/x"),
         ("--out", "/dev/null")),
    # --- the command itself ---
    Case("no command", (), ("command",)),
    Case("unknown command", ("fly",), ("'fly'",)),
]


def entry_point() -> list[str]:
    """The installed console script ``kns`` beside this interpreter (else the module)."""
    script = Path(sys.executable).with_name("kns")
    return [str(script)] if script.exists() else [sys.executable, "-m", "kns_service.cli"]


# A fresh interpreter that imports kns once, then runs each request's command line in a
# child forked from that state: kns_service.cli.main with the child's own working folder,
# stdin (/dev/null), stdout and stderr (files) and logging, exactly as the console script
# (`sys.exit(main())`) would run it, without paying the interpreter's start and the
# imports (1.5 s) again for every case. An exception that escapes main is printed as the
# interpreter would print it.
_SERVER = r"""
import json, os, sys, traceback
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import kns_service.cli, kns_service.logreplay, kns_service.replay, sim_link.scenario
import drivers.logs.dataflash, drivers.logs.tlog, drivers.logs.ulog
print("ready", flush=True)
for request in sys.stdin:
    folder, out, err, argv = json.loads(request)
    pid = os.fork()
    if pid == 0:
        os.chdir(folder)
        os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
        for fd, path in ((1, out), (2, err)):
            os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
        try:
            rc = kns_service.cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException:
            traceback.print_exc()
            rc = 1
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc if isinstance(rc, int) else 1)
    print(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
"""


class Kns:
    """Runs ``kns ARGV`` in a folder (see _SERVER); ``close()`` when done."""

    def __init__(self):
        self._tmp = tempfile.TemporaryDirectory()
        self._proc = subprocess.Popen([sys.executable, "-c", _SERVER], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout.readline().strip() == "ready"

    def __call__(self, argv, folder: Path) -> subprocess.CompletedProcess:
        out, err = (Path(self._tmp.name) / name for name in ("stdout", "stderr"))
        self._proc.stdin.write(json.dumps([str(folder), str(out), str(err), list(argv)]) + "\n")
        self._proc.stdin.flush()
        rc = int(self._proc.stdout.readline())
        return subprocess.CompletedProcess(["kns", *argv], rc, out.read_text(), err.read_text())

    def close(self) -> None:
        self._proc.stdin.close()
        self._proc.wait(30)
        self._tmp.cleanup()


def run_case(case: Case, folder: Path, kns: Kns) -> subprocess.CompletedProcess:
    """Write the case's files into ``folder`` and run its command line there."""
    for name, content in case.files.items():
        (folder / name).write_bytes(content(folder) if callable(content) else content)
    return kns([a.replace("{logs}", str(LOGS)) for a in case.argv], folder)


def normalized(line: str) -> str:
    """The message as the table shows it: shared logs as ../shared/data/logs, and the
    resolver's own words (they differ with the network) left out."""
    line = line.replace(str(LOGS), SHARED)
    return re.sub(r"does not resolve \([^)]*\)", "does not resolve (the resolver's reason)", line)


def table_row(case: Case, message: str) -> str:
    return f"| {case.what} | `{case.command()}` | `{normalized(message)}` | 2 |"


def markdown() -> str:
    rows, kns = [], Kns()
    for case in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            res = run_case(case, Path(tmp), kns)
        lines = res.stderr.splitlines()
        if res.returncode != 2 or len(lines) != 1:
            raise SystemExit(f"{case.what}: exit {res.returncode}, stderr:\n{res.stderr}")
        rows.append(table_row(case, lines[0]))
    kns.close()
    head = DOCS.read_text().split("<!-- table -->")[0]
    return (head + "<!-- table -->\n| bad input | command | the one line on stderr | exit |\n"
            "|---|---|---|---|\n"
            + "\n".join(rows) + "\n")


if __name__ == "__main__":
    text = markdown()
    if "--write" in sys.argv:
        DOCS.write_text(text)
    else:
        sys.stdout.write(text)
