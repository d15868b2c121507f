"""The firmware's ARM build: the netduinoplus2 images (STM32F405, Cortex-M4F) under QEMU.

The images build with the firmware's warning flags, small and without a heap; the 30 s sine and
step replays through the ARM build give the host build's and the Python loop's outputs bit for
bit; a tick costs what ``tentacle bench firmware`` reports and stays below 10 % of the
millisecond; a machine without the tools gets one line naming what to install. The board on a
pty and in the loop: tests/test_firmware_qemu.py.

Without qemu-system-arm or the ARM toolchain the module skips with the line that says what to
install; with ``TENTACLE_REQUIRE_QEMU=1`` (CI, ``.ci/run``) it fails instead.
"""

import json
import os

import jax
import numpy as np
import pytest

import segment
import segment.firmware as fw
import sims
from tests.test_firmware_ctrl import (
    DECOY_EVERY,
    DURATION_S,
    GAP,
    SETPOINT_EVERY,
    SINE_CASES,
    STEP_CASES,
    STEP_LEVELS_DEG,
    assert_common_events,
    replay,
    row,
    with_faults,
)
from tests.test_firmware_laws import law_params

MISSING = fw.missing_tools()
if MISSING and os.environ.get("TENTACLE_REQUIRE_QEMU") == "1":
    raise RuntimeError(MISSING)  # CI installs the tools: a skip there would hide the ARM build
pytestmark = [pytest.mark.slow, pytest.mark.skipif(MISSING is not None, reason=str(MISSING))]

SEG_OUT_SAFE, SEG_OUT_TRIPPED = 1, 4  # seg_output_t.flags bits (seg_ctrl.h)


def test_the_images_build_with_the_firmware_flags_no_heap_and_small():
    for image in fw.IMAGES:
        size = fw.image_size(fw.build_image(image))
        assert size["flash_bytes"] < 32 * 1024 and size["data"] < 64, (image, size)
    elf = fw.build_image("segment")
    symbols = fw.symbols(elf)
    assert not {"malloc", "_sbrk", "free", "printf", "_write"} & set(symbols)  # no heap, no C library I/O
    assert {"seg_update", "seg_app_tick", "SysTick_Handler", "USART1_IRQHandler", "Reset_Handler"} <= set(symbols)
    assert symbols["vector_table"] == 0x08000000  # the STM32F4's flash, where the ROM boots from
    assert set(fw.WARNINGS) <= set(fw.arm_flags()) and "-ffp-contract=off" in fw.arm_flags()


# -- bit-identical replays: the ARM build, the host build and the Python loop -----------------------------------------

#: The law family on the ARM build: every law at its defaults, and ``combined`` with gains none a
#: power of two (tests/test_firmware_laws.py runs them with u_ff on the host).
ARM_LAWS = (*segment.LAWS, "combined")
ARM_LAW_OVERRIDES = dict(normalization=3.0, sigma=0.3, gamma_bias=70.0, bias_limit=5.0)


def _experiment(kind):
    """The host parity tests' experiment (tests/test_firmware_ctrl.py): params, full-rate readings
    with failed reads, references, the loop's mode and horizon; ``laws``: the sine experiment with
    one segment per law of :data:`ARM_LAWS`."""
    if kind == "laws":
        n = len(ARM_LAWS)
        rows = [law_params([law], {law: ARM_LAW_OVERRIDES} if i == n - 1 else None, bm=80.0)
                for i, law in enumerate(ARM_LAWS)]
        params = jax.tree.map(lambda *a: np.concatenate(a), *rows)
        names, freqs = [("1", "2", "3")[i % 3] for i in range(n)], np.array([(0.5, 2.0)[i % 2] for i in range(n)])
        controller, reference = segment.adaptive_mrac(), sims.sine(np.full(n, 30.0), freqs)
        mode, horizon = "u_c", 0
    elif kind == "sine":
        names, freqs, gammas, amps, bms, tmins, tmaxs = map(list, zip(*SINE_CASES))
        params = segment.controller_params(gamma_paper=np.array(gammas), bm=np.array(bms), theta_min=np.array(tmins),
                                           theta_max=np.array(tmaxs), hold_s=0.05)
        controller, reference = segment.mrac(), sims.sine(np.array(amps), np.array(freqs))
        mode, horizon = "u_c", 0
    else:
        names, tmins, tmaxs = map(list, zip(*STEP_CASES))
        params = segment.controller_params(gamma_paper=0.02, bm=segment.BM_STEP_PAPER, theta_min=np.array(tmins),
                                           theta_max=np.array(tmaxs), hold_s=0.05)
        levels = segment.deg_to_rad(np.repeat(np.array(STEP_LEVELS_DEG)[:, None], len(names), axis=1))
        controller = segment.inverse_dynamics_mrac(segment.HORIZON_TICKS_PAPER)
        reference = sims.steps(np.arange(len(STEP_LEVELS_DEG)) * 3.0, levels)
        mode, horizon = "x_d", segment.HORIZON_TICKS_PAPER
    trace = sims.rollout(controller, params, sims.named_actuators(names), reference, DURATION_S, full_rate=True)
    return params, with_faults(trace.x), np.asarray(trace.reference, np.float32), mode, horizon


def _offers(reference):
    """``replay``'s setpoints as replay_on_arm takes them: before tick k, every SETPOINT_EVERY but
    in the gap, a decoy first every DECOY_EVERY (newest wins)."""
    offers = []
    for ref in reference:
        o = {}
        for k in range(0, len(ref), SETPOINT_EVERY):
            if not GAP[0] <= k < GAP[1]:
                decoy = [(float(ref[k] + np.float32(5.0)), 2 * k)] if k % DECOY_EVERY == 0 else []
                o[k] = decoy + [(float(ref[k]), 2 * k + 1)]
        offers.append(o)
    return offers


@pytest.mark.parametrize("kind", ["sine", "step", "laws"])
def test_the_30_s_replays_give_the_host_builds_and_the_python_loops_outputs_bit_for_bit(kind):
    params, x, reference, mode, horizon = _experiment(kind)
    n, ticks = x.shape
    arm = fw.replay_on_arm([fw.seg_params(row(params, i), horizon, 100) for i in range(n)], x, _offers(reference))
    fields = segment.embedded.SAMPLE_FIELDS
    rows = np.stack([arm[f].T for f in fields], axis=1)  # (T, 6, n), as replay gives them
    python, host = replay(params, x, reference, mode)
    for name, other in (("host build", host), ("Python loop", python)):
        same = rows.view(np.uint32) == other["rows"].view(np.uint32)
        assert same.all(), (name, {f: int((~same[:, j]).sum()) for j, f in enumerate(fields)})
        assert np.array_equal(arm["flags"].T & SEG_OUT_SAFE != 0, other["safe"]), name
    assert np.all(arm["tick"] == np.arange(ticks))
    if kind == "laws":  # the gains are the laws' (the bias moves the duty where it is on)
        gains = fw.seg_params(row(params, n - 1), horizon, 100)
        assert gains.normalization == 3.0 and gains.gamma_bias == 70.0 and np.ptp(rows[:, 3], axis=0).min() > 0.01
        return
    tripped = arm["flags"].T & SEG_OUT_TRIPPED != 0
    # the guards acted as on the host: the start hold, the watchdog gap, the failed reads, the saturations
    assert_common_events({"x": x, "fw": {"rows": rows, "tripped": tripped, "safe": arm["flags"].T & SEG_OUT_SAFE != 0,
                                         "trips": tripped.sum(axis=0)}})


# -- the tick's cost, counted by QEMU ---------------------------------------------------------------------------------

def test_a_tick_costs_under_10_percent_of_the_millisecond_on_a_168_mhz_m4f():
    """Instructions counted exactly (QEMU -icount), cycles from the Cortex-M4 timings of the
    instructions the worst ticks execute (ART hitting; the bound with every taken branch
    missing it is reported, not asserted)."""
    cost, model = fw.tick_instructions(), fw.tick_cycles()
    assert 100 < cost["core_xd"]["mean"] < 400  # seg_update alone (callgrind's host figure: 192)
    budget = fw.CORE_MHZ * 1e3 * 0.10  # 10 % of 1 ms at 168 MHz [cycles]
    worst = max(cost[k]["max"] for k in cost if isinstance(cost[k], dict))
    assert 1.0 <= model["cpi_mean"] <= model["cpi_max"] < 2.0
    assert worst * model["cpi_max"] < budget, (worst, model["cpi_max"], cost)
    assert cost["tick_uc"]["mean"] * model["cpi_max"] < 0.02 * budget * 10  # typical: under 2 % of the ms
    assert max(t["instructions"] for t in model["ticks"]) <= worst
    assert cost["rx_byte"]["mean"] < 40  # the receive interrupt's work per byte (a frame's end copies it)


def test_bench_firmware_reports_the_arm_cycles_per_tick_beside_the_host_estimate(cli):
    result = cli("bench", "firmware", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    cycles = report["arm_cycles_per_tick"]
    assert 0 < cycles["typical"] < cycles["worst"] < cycles["budget_10_percent"] == fw.CORE_MHZ * 100
    assert report["tick"]["worst_tick"]["cycles"] == cycles["worst"] and report["tick"]["mhz"] == fw.CORE_MHZ
    assert report["tick_host_callgrind"]["instructions_per_tick"] > 0  # the earlier estimate, kept
    assert report["board_image"]["data"] == 0 and 0 < report["board_image"]["flash_bytes"] < 32 * 1024


# -- a machine without the tools --------------------------------------------------------------------------------------

def test_a_machine_without_the_tools_gets_one_line_naming_them(monkeypatch, cli, tmp_path):
    monkeypatch.setenv("PATH", "/nonexistent")
    assert fw.INSTALL_HINT in fw.missing_tools()
    for call in (fw.qemu_system_arm, lambda: fw.build_image("segment", extra_flags=("-DNEVER_CACHED",))):
        with pytest.raises(fw.FirmwareBuildError) as err:
            call()
        assert "\n" not in str(err.value) and fw.INSTALL_HINT in str(err.value)
    # the command that needs them says so in one line, before it touches its output or starts a process
    out = tmp_path / "demo"
    result = cli("demo", "--sil", "qemu", "--segments", "2", "--duration", "1", "--trajectory", "knob", "--no-rrd",
                 "--out", str(out))
    assert result.returncode == 2 and not out.exists()
    assert result.stderr.strip().splitlines() == [f"tentacle: error: qemu-system-arm not found: running the board "
                                                  f"images needs {fw.INSTALL_HINT}"]
