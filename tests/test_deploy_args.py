"""The deploy commands' arguments, checked before anything is touched: one line, exit 2, every file as it was.

In-process (the ``cli`` fixture): a command refused on its arguments starts no process and opens
no session, so a subprocess would add nothing but its start-up.
"""

import os
import stat

import pytest

import transport
from tentacle.cli import build_parser

#: Every kind of bad value, per command: (arguments, what the one error line must name).
#: ``{D}`` is the directory holding a previous run's outputs, ``{K}`` a credential set in it.
BAD = {
    "demo": [
        (["--segments", "2", "--watchdog-ms", "0"], "--watchdog-ms must be in 20..60000 ms"),
        (["--segments", "2", "--watchdog-ms", "-5"], "--watchdog-ms must be in 20..60000 ms"),
        (["--segments", "2", "--watchdog-ms", "nan"], "--watchdog-ms must be finite, got nan"),
        (["--segments", "2", "--watchdog-ms", "1e9"], "--watchdog-ms must be in 20..60000 ms"),
        (["--segments", "2", "--watchdog-ms", "0", "--sil"], "--watchdog-ms must be in 20..60000 ms"),
        (["--segments", "2", "--seed", "-1"], "--seed must be an integer in 0..4294967295"),
        (["--segments", "2", "--seed", "x"], "argument --seed: invalid int value: 'x'"),
        (["--segments", "0"], "--segments must be an integer in 1..65536, got 0"),
        (["--segments", "2", "--segments-per-node", "0"], "--segments-per-node must be an integer in 1..65536"),
        (["--segments", "2", "--duration", "inf"], "--duration must be finite, got inf"),
        (["--segments", "2", "--duration", "0"], "--duration must be a time >= 0.01 s, got 0.0"),
        (["--segments", "2", "--duration", "1e9"], "more than half the"),
        (["--segments", "300", "--trajectory", "circle"], "256"),
    ],
    "coordinator": [
        (["--rrd", "{D}/prev.rrd", "--duration", "inf"], "--duration must be a finite number > 0, got inf"),
        (["--rrd", "{D}/prev.rrd", "--duration", "1e9"], "more than half the"),
        (["--rrd", "{D}/prev.rrd", "--wait", "0"], "--wait must be an integer in 1..8"),
        (["--rrd", "{D}/prev.rrd", "--wait-timeout", "nan"], "--wait-timeout must be a finite number > 0, got nan"),
        (["--rrd", "{D}/prev.rrd", "--seed", "-3"], "--seed must be an integer in 0..4294967295"),
        (["--rrd", "{D}/prev.rrd", "--connect", "tcp/127.0.0.1:99999"], "port 99999 is outside 1..65535"),
        (["--rrd", "{D}/prev.rrd", "--connect", "tls/127.0.0.1:7447", "--tls-ca", "{D}/missing.pem"],
         "missing.pem: cannot read the TLS CA (no such file or directory)"),
        (["--rrd", "{D}/prev.rrd", "--connect", "tls/127.0.0.1:7447", "--tls-ca", "{D}/prev.log"],
         "prev.log: the TLS CA is not a PEM certificate"),
        (["--rrd", "{D}/prev.rrd", "--connect", "serial//dev/ttyUSB0"], "serial links are not compiled"),
        (["--rrd", "{D}/prev.rrd", "--angles-csv", "{D}/missing.csv"], "missing.csv"),
        (["--rrd", "{D}"], "--rrd {D}: is a directory"),
    ],
    "keys": [
        (["--out", "{K}"], "holds a credential set already"),
        (["--out", "{K}", "--force", "--rotate", "router"], "rotate keeps the CA and force replaces it"),
        (["--out", "{K}", "--host", ""], "--host must be a host name or an IP address"),
        (["--out", "{D}/trace.csv"], "exists and is not a directory"),
    ],
    "segment": [
        (["--ids", "0,7-5", "--stats", "{D}/stats.json"], "--ids range '7-5' runs backwards"),
        (["--ids", "0,0", "--stats", "{D}/stats.json"], "--ids name segment 0 twice"),
        (["--ids", "x", "--stats", "{D}/stats.json"], "--ids must be a list like 0-3,7"),
        (["--ids", "9", "--stats", "{D}/stats.json"], "segment ids must be in 0..7, got [9]"),
        (["--watchdog-ms", "0", "--stats", "{D}/stats.json"], "--watchdog-ms must be in 20..60000 ms"),
        (["--duration", "inf", "--stats", "{D}/stats.json"], "--duration must be a finite number > 0, got inf"),
        (["--telemetry-hz", "inf", "--stats", "{D}/stats.json"], "--telemetry-hz must be a finite number"),
        (["--seed", "4294967296", "--stats", "{D}/stats.json"], "--seed must be an integer in 0..4294967295"),
        (["--connect", "tcp/127.0.0.1:99999", "--stats", "{D}/stats.json"], "port 99999 is outside 1..65535"),
        (["--connect", "tcp/127.0.0.1", "--stats", "{D}/stats.json"], "the address must be HOST:PORT"),
        (["--user", "segment", "--password-file", "{D}/open.password", "--stats", "{D}/stats.json"],
         "open.password: the password file is readable by every user (mode 644)"),
        (["--stats", "{D}"], "--stats {D}: is a directory"),
    ],
    "bridge": [
        (["--line", "/dev/null=0"], "/dev/null: not a serial line"),
        (["--line", "{D}/no-such-port=0"], "no-such-port: no such file or directory"),
        (["--line", "/dev/ptmx=0", "--line", "/dev/ptmx=1"], "port /dev/ptmx is given twice"),
        (["--line", "/dev/ptmx=0", "--line", "/dev/tty0=0"], "segment 0 is given twice"),
        (["--line", "/dev/ptmx"], "--line must be PORT=SEGMENT_ID"),
        (["--line", "/dev/ptmx=0", "--baud", "0"], "--baud must be a finite number > 0"),
    ],
    "bench": [
        (["link", "--duration", "0", "--out", "{D}"], "--duration must be a finite number >= 1, got 0.0"),
        (["link", "--duration", "inf", "--out", "{D}"], "--duration must be a finite number >= 1, got inf"),
        (["link", "--duration", "1e9", "--out", "{D}"], "more than half the"),
        (["link", "--sizes", "8,x", "--out", "{D}"], "--sizes must be comma-separated positive integers, got '8,x'"),
        (["link", "--sizes", "0", "--out", "{D}"], "--sizes entries must be a positive integer"),
        (["link", "--kill-trials", "-1", "--out", "{D}"], "--kill-trials must be an integer >= 0, got -1"),
        (["link", "--kill-trials", "x", "--out", "{D}"], "argument --kill-trials: invalid int value: 'x'"),
    ],
}


def previous_run(root):
    """A directory holding what earlier runs left: a demo's outputs, a recording and its logs,
    a node's stats, a credential set."""
    d = root / "previous"
    d.mkdir()
    for name, text in {"trace.csv": "t,u,x,segment,experiment,x_m,theta,u_c,duty_pct\n0.0,0,0,0,0,0,1,0,50\n",
                       "node-0.json": "{\"ticks\": 1}\n", "node-0.log": "a node's log\n", "record.log": "recorder\n",
                       "demo.rrd": "an earlier recording", "summary.json": "{}\n", "prev.rrd": "the user's recording",
                       "prev.log": "a log the user keeps\n", "prev.rrd.log": "the recorder's earlier log\n",
                       "stats.json": "{\"ticks\": 2}\n", "open.password": "s3cret\n"}.items():
        (d / name).write_text(text)
    os.chmod(d / "open.password", 0o644)
    transport.write_credentials(d / "keys")
    return d


def snapshot(d):
    """Every file under ``d``: its bytes, mode and modification time [ns]."""
    return {str(p.relative_to(d)): (p.read_bytes(), stat.S_IMODE(p.stat().st_mode), p.stat().st_mtime_ns)
            for p in sorted(d.rglob("*")) if p.is_file()}


def test_every_deploy_command_refuses_each_bad_value_in_one_line_and_leaves_every_file_as_it_was(cli, tmp_path):
    d = previous_run(tmp_path)
    before = snapshot(d)
    for command, cases in BAD.items():
        for args, named in cases:
            args = [a.replace("{D}", str(d)).replace("{K}", str(d / "keys")) for a in args]
            out_args = ["--out", str(d)] if command == "demo" else []
            result = cli(command, *args, *out_args)
            lines = result.stderr.strip().splitlines()
            where = f"tentacle {command} {' '.join(args)}: {result.stderr}"
            assert result.returncode == 2, where
            assert len(lines) == 1 and lines[0].startswith("tentacle: error: "), where
            assert named.replace("{D}", str(d)) in lines[0], where
            assert ".rs:" not in lines[0] and "Traceback" not in result.stderr, where
            assert snapshot(d) == before, f"{where}: a file changed"


def test_the_help_says_what_the_code_does():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices  # the subcommands' parsers
    coordinator = sub["coordinator"].format_help()
    assert "[deg]" in coordinator and "rad]" not in coordinator.split("--angles-csv", 1)[1].split("--waypoints")[0]
    for command in ("segment", "demo"):
        text = " ".join(sub[command].format_help().split())
        assert "20..60000" in text and "wall clock" in text  # the watchdog's range and its clock
    assert "FILE.log" in " ".join(coordinator.split())  # the recorder's log: a name derived from --rrd, documented
    keys = " ".join(sub["keys"].format_help().split())
    assert "--force" in keys and "--rotate {router,passwords}" in keys


@pytest.mark.parametrize("text, message", [
    ("0-3,7", None), ("5", None), ("2-2", None),
    ("7-5", "runs backwards"), ("0,1,1", "twice"), ("-1", "ids >= 0"), ("0-70000", "0..65535"), ("", "like 0-3,7"),
])
def test_parse_ids_refuses_what_would_host_other_segments_than_asked(text, message):
    import segment
    from tentacle.deploy import parse_ids

    if message is None:
        assert parse_ids(text) == {"0-3,7": [0, 1, 2, 3, 7], "5": [5], "2-2": [2]}[text]
    else:
        with pytest.raises(segment.ParameterError, match=message):
            parse_ids(text)


def test_record_refuses_a_count_of_zero_and_makes_no_file(cli, tmp_path):
    result = cli("record", "--rrd", str(tmp_path / "r.rrd"), "--expect", "0")
    assert result.returncode == 2 and "tentacle: error: --expect must be a positive integer" in result.stderr
    assert not (tmp_path / "r.rrd").exists()
