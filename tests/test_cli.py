import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time

import pytest
from fastapi import FastAPI

from service.cli import main
from service.server import serving_in_thread


def test_bench_planner_prints_the_documented_json(capsys):
    assert main(["bench", "planner", "--json", "--repeats", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [case["rollouts"] for case in report["cases"]] == [441, 2000, 10000]
    for case in report["cases"]:
        assert case["steps"] == 30 and case["median_ms"] > 0
        assert case["us_per_rollout"] == case["median_ms"] * 1e3 / case["rollouts"]
    assert report["reference"]["rollouts"] == 441 and report["reference"]["median_ms"] > 0
    assert report["speedup_vs_reference"] > 1.0
    assert report["fusion"]["hazards"] == 8 and report["device"] == "cpu"


def test_tour_exercises_the_three_endpoints_and_only_the_risk_maps_avoid_the_pothole(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["tour"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["service"]["reasoner"] == "heuristic-cv"
    assert report["reason"]["cached_first_then_second"] == [False, True]
    assert [h["label"] for h in report["reason"]["hazards"]] == ["pothole"]
    (pothole,) = report["riskmap"]["hazards"]
    assert pothole["depth_status"] == "ok" and abs(pothole["depth_m"] - 0.08) < 0.01
    assert report["riskmap"]["no_vlm_totals"][0] < pothole["total"]
    assert (tmp_path / report["riskmap"]["heat_view"]).read_bytes().startswith(b"\x89PNG")
    plans = report["plans"]
    assert plans["dwa"]["body_touches_pothole"]
    assert not plans["full"]["body_touches_pothole"] and not plans["no-vlm"]["body_touches_pothole"]


def test_bench_step_prints_every_stages_median(capsys):
    assert main(["bench", "step", "--frames", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 3
    stages = report["median_ms"]
    assert {"render", "decode_depth", "riskmap_engine", "road_plane", "relief", "encode_cost_png"} <= set(stages)
    assert all(value > 0 for value in stages.values())


def test_bench_loop_prints_the_cpu_of_each_side_per_step(capsys):
    assert main(["bench", "loop", "--trials", "1", "--jobs", "1", "--riskmap-every", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["trials"] == 1 and report["riskmap_every"] == 4 and report["steps"] > 100
    assert report["replicas"] == 1  # one per job by default
    assert report["service_cpu_ms_per_step"] > 0 and report["client_cpu_ms_per_step"] > 0
    assert 0 < report["cores_busy"] <= (os.cpu_count() or 1)


SCENARIO = "clients/sim/scenarios/paper-1-small-pothole-in-lane.json"


def _closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def bad_scenario(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("scenarios") / "bad.json"
    path.write_text(json.dumps({"name": "bad", "road": {"kind": "straight"}}))
    return str(path)


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """``aras argv`` exits with status 2 and one line on stderr (no traceback, no usage block); that line."""
    try:
        status = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        status = exit_.code
    captured = capsys.readouterr()
    assert status == 2, captured.err
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--scenario", "missing.json"],
        ["eval", "--scenarios", SCENARIO, "missing.json"],
        ["perception", "--scenarios", "missing.json"],
        ["carla", "--scenario", "missing.json"],
        ["bench", "loop", "--scenario", "missing.json"],
    ],
)
def test_a_missing_scenario_file_is_one_line_naming_it(capsys, argv):
    assert _one_line_error(capsys, argv).endswith("missing.json: cannot read: No such file or directory")


@pytest.mark.parametrize("command", [["sim", "--scenario"], ["eval", "--scenarios"], ["carla", "--scenario"]])
def test_a_bad_scenario_file_is_one_line_naming_its_fields(capsys, bad_scenario, command):
    line = _one_line_error(capsys, [*command, bad_scenario])
    assert line.startswith(f"aras {command[0]}: {bad_scenario}: ") and "road.length_m: Field required" in line


@pytest.mark.parametrize("option", ["--jobs", "--riskmap-every"])
@pytest.mark.parametrize(
    ("prog", "command"),
    [("aras sim", ["sim", "--scenario", SCENARIO]), ("aras eval", ["eval"]), ("aras bench loop", ["bench", "loop"])],
)
def test_a_count_below_one_is_one_line(capsys, prog, command, option):
    line = _one_line_error(capsys, [*command, option, "0"])
    assert line == f"{prog}: error: argument {option}: must be >= 1, got 0 (see {prog} --help)"


@pytest.mark.parametrize("methods", ["full,ghost", ","])
def test_unknown_benchmark_methods_are_one_line(capsys, methods):
    line = _one_line_error(capsys, ["eval", "--benchmark", "--methods", methods])
    assert line.startswith(
        "aras eval: error: argument --methods: methods are a comma list of dwa, no-vlm, full, oracle"
    )


def test_the_parser_spells_the_simulator_methods():
    from clients.sim.loop import ALL_METHODS
    from service.cli import _METHODS

    assert tuple(ALL_METHODS) == _METHODS


@pytest.mark.parametrize(
    "command",
    [
        ["sim", "--scenario", SCENARIO],
        ["eval"],
        ["carla", "--scenario", SCENARIO],
        ["bench", "http"],
        ["bench", "budget"],
        ["loadtest"],
    ],
)
def test_an_unreachable_url_is_one_line_before_anything_starts(capsys, command):
    url = f"http://127.0.0.1:{_closed_port()}"
    line = _one_line_error(capsys, [*command, "--url", url])
    assert line.startswith(f"aras {command[0]}: --url {url}: no service answers there")


def test_a_url_that_is_no_aras_service_is_one_line(capsys):
    with serving_in_thread(FastAPI()) as url:  # answers 404 to /livez
        line = _one_line_error(capsys, ["sim", "--scenario", SCENARIO, "--url", url])
    assert line == f"aras sim: --url {url}: GET /livez answered 404, not an ARAS service"


def test_replicas_are_refused_beside_a_given_service(capsys):
    given = ["--url", "http://127.0.0.1:9", "--replicas", "2"]
    for command in (["sim", "--scenario", SCENARIO, *given], ["eval", *given]):
        line = _one_line_error(capsys, command)
        assert line.endswith("--replicas starts services for the run; it cannot be given with --url")


def test_eval_drives_a_job_per_core_by_default_but_sim_one_trial_at_a_time():
    from service.cli import _parser

    assert _parser().parse_args(["eval"]).jobs == min(os.cpu_count() or 1, 4)
    assert _parser().parse_args(["sim", "--scenario", "any.json"]).jobs == 1


def test_bench_reasoner_reports_both_services_and_the_slow_ones_waits(capsys, monkeypatch):
    monkeypatch.delenv("ARAS_REASON_WAIT_MS", raising=False)  # the service's default wait, not the suite's
    assert main(["bench", "reasoner", "--delay", "2", "--requests", "12"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["requests"] == 12 and report["reasoner_delay_s"] == 2.0
    for side in ("embedded", "slow_vlm"):
        assert 0 < report[side]["p50_ms"] <= report[side]["p99_ms"]
    assert report["p99_ratio"] == round(report["slow_vlm"]["p99_ms"] / report["embedded"]["p99_ms"], 3)
    reasoner = report["slow_vlm_reasoner"]
    assert reasoner["background_started"] >= 1
    # ARAS_REASON_WAIT_MS = 30: however loaded the host, no /riskmap waited anywhere near the VLM's 2 s.
    assert reasoner["longest_wait_within_s"] <= 1.0


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state, parent, ...); None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _alive(fields: list[str] | None) -> bool:
    return fields is not None and fields[0] != "Z"


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (from /proc: Linux)."""
    stats = {int(entry): _stat(int(entry)) for entry in os.listdir("/proc") if entry.isdigit()}
    return [child for child, fields in stats.items() if _alive(fields) and fields[1] == str(pid)]


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads child processes from /proc")
def test_sigterm_stops_the_services_a_command_started(tmp_path):
    """``kill`` of an ``aras eval`` must not leave the replicas and job processes it started running (its finally
    blocks stop them)."""
    command = [sys.executable, "-m", "service.cli", "eval", "--benchmark", "--count", "20", "--methods", "full"]
    command += ["--jobs", "2", "--latency", "none", "--out", str(tmp_path)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    started: list[int] = []
    try:
        seen, deadline = b"", time.monotonic() + 120.0
        while b"aras eval --benchmark: [" not in seen:  # the progress bar: its service is up and driving
            assert time.monotonic() < deadline and process.poll() is None, seen.decode(errors="replace")
            if select.select([process.stderr], [], [], 1.0)[0]:
                seen += os.read(process.stderr.fileno(), 4096)
        started += _children(process.pid)
        assert len(started) >= 3, f"the eval started {started}: not its service and two job processes"
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 30.0  # each was told to stop; it may take a moment to exit
        while alive := [pid for pid in started if _alive(_stat(pid))]:
            assert time.monotonic() < deadline, f"processes {alive} outlived the eval"
            time.sleep(0.05)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stderr.close()
        for pid in started:  # where the test failed, what outlived the eval does not outlive the test
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
