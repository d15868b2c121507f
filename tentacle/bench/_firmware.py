"""``tentacle bench firmware``: the firmware's size on a Cortex-M4F, its cost per tick, and its serial link.

* Size: the core (``seg_ctrl.c``) and the codec (``seg_wire.c``, ``seg_cobs.c``) cross-compiled
  with ``arm-none-eabi-gcc -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -mthumb -Os``
  (the firmware's warning flags), ``text``/``data``/``bss`` from ``arm-none-eabi-size``; RAM per
  segment is what one segment needs on the target (``seg_ctrl_t``, ``seg_rx_t``, a 10-tick
  telemetry batch, one encoded telemetry frame and the UART receive buffer), their sizes read
  from the ARM object's symbols, not the host's.
* The board image: text/data/bss of the netduinoplus2 segment image (``segment/firmware/boards/``:
  the core, the codec, ``seg_app``, the STM32F405 drivers and the plant stand-in), linked with the
  firmware's flags (``segment.firmware.ARM_FLAGS``).
* Cost (``tick``): the ARM build's tick, counted by QEMU. Instructions are exact (``-icount``:
  one nanosecond of virtual time per instruction, read from TIM2 around each ``board_tick``):
  ``seg_update`` alone, the typical tick (a setpoint every 10 ticks, telemetry) and the worst
  (every tick receives a setpoint and a config query, plus the batch, COBS or diagnostics work
  of that tick). Cycles are instructions times the cycles per instruction of a Cortex-M4 model of
  the instructions the worst ticks execute (``segment.firmware.tick_cycles``: the TRM's timings,
  taken branches 1 + 2, the STM32F4's ART accelerator hitting), at 168 MHz; the bound with the
  ART missing at every taken branch (5 wait states) is reported beside it.
* ``arm_cycles_per_tick``: the headline of ``tick``: cycles of the typical tick (u_c and x_d
  mode) and of the worst, beside ``budget_10_percent`` (10 % of the 1 ms tick at 168 MHz).
* ``tick_host_callgrind``: the earlier estimate, kept for comparison: instructions per tick of
  ``seg_update`` (x_d mode) under callgrind on the host build, at 168 MHz and one instruction
  per cycle.
* Link: the config round trip (coordinator -> bridge -> line -> firmware -> back) over a
  modelled UART at 115200 baud and 1 Mbaud, and the most telemetry ticks per second each rate
  carries with the wire format's framing.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import segment.firmware as _firmware
import transport

CORTEX_M4F = ("-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb", "-Os", "-ffunction-sections",
              "-fdata-sections")
CORE, CODEC = ("seg_ctrl.c",), ("seg_wire.c", "seg_cobs.c")
TELEMETRY_BATCH = 10
_RAM_PROBE = f"""
#include "seg_ctrl.h"
#include "seg_wire.h"
#include "seg_cobs.h"
seg_ctrl_t probe_ctrl;
seg_rx_t probe_rx;
seg_sample_t probe_batch[{TELEMETRY_BATCH}];
unsigned char probe_frame[SEG_COBS_MAX_ENCODED(SEG_TELEMETRY_FRAME_SIZE({TELEMETRY_BATCH})) + 2u];
unsigned char probe_uart_rx[SEG_COBS_MAX_ENCODED(SEG_CONFIG_FRAME_SIZE) + 2u];
"""
_TICK_DRIVER = """
#include <stdio.h>
#include "seg_ctrl.h"
int main(int argc, char **argv) {
    (void)argv;
    seg_params_t p = {4000.f, 460.f, 100.f, 0.05f, 30.f, 65.6f, 1.f, 0.f, 10.f, 50.f, 20.f, 80.f, 0.001f, 10u, 100u,
                      0.f, 0.f, 0.f, 0.f, 0.f, 6.f};
    seg_ctrl_t c;
    if (seg_init(&c, &p) != SEG_CTRL_OK) return 1;
    unsigned ticks = (unsigned)(argc > 1 ? 100000 : 1);
    float acc = 0.f, x = 0.f;
    for (unsigned n = 0; n < ticks; n++) {
        if (n % 10u == 0u) seg_offer_setpoint(&c, 0.3f, 0.f, n);
        seg_output_t o = seg_update(&c, x);
        x += 0.001f * (o.duty - 50.f) * 0.01f;
        acc += o.duty;
    }
    printf("%f\\n", (double)acc);
    return 0;
}
"""


def cross_size(workdir: Path) -> dict:
    """The firmware's size on a Cortex-M4F (``arm-none-eabi-gcc`` with the firmware's flags): text, data and
    bss of the loop core and of the codec, and the RAM one segment's state takes [bytes]."""
    cc, size, nm = (shutil.which(t) for t in ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm"))
    if cc is None or size is None or nm is None:
        raise _firmware.FirmwareBuildError("no arm-none-eabi toolchain (Debian: apt-get install gcc-arm-none-eabi "
                                           "libnewlib-arm-none-eabi)")
    flags = [*_firmware.WARNINGS, *CORTEX_M4F, f"-I{_firmware.FIRMWARE_DIR}"]

    def compile_objects(sources) -> list:
        objects = []
        for src in sources:
            path = Path(src) if Path(src).is_absolute() else _firmware.FIRMWARE_DIR / src
            obj = workdir / (path.stem + ".o")
            result = subprocess.run([cc, *flags, "-c", str(path), "-o", str(obj)], capture_output=True, text=True)
            if result.returncode:
                raise _firmware.FirmwareBuildError(result.stderr)
            objects.append(obj)
        return objects

    def text_data_bss(objects) -> dict:
        out = subprocess.run([size, "-t", *map(str, objects)], capture_output=True, text=True, check=True).stdout
        text, data, bss = (int(v) for v in out.strip().splitlines()[-1].split()[:3])
        return {"flash_bytes": text + data, "text": text, "data": data, "bss": bss}

    report = {"core": text_data_bss(compile_objects(CORE)), "codec": text_data_bss(compile_objects(CODEC))}
    probe = workdir / "ram_probe.c"
    probe.write_text(_RAM_PROBE)
    (obj,) = compile_objects([probe])
    symbols = subprocess.run([nm, "-S", "--size-sort", str(obj)], capture_output=True, text=True, check=True).stdout
    sizes = {m.group(2): int(m.group(1), 16) for m in re.finditer(r"^[0-9a-f]+ ([0-9a-f]+) \w (probe_\w+)$",
                                                                    symbols, re.M)}
    report["ram_per_segment"] = {"bytes": sum(sizes.values()), **{k.removeprefix("probe_"): v for k, v in sizes.items()}}
    report["total_flash_bytes"] = report["core"]["flash_bytes"] + report["codec"]["flash_bytes"]
    report["compiler"] = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    report["flags"] = " ".join(CORTEX_M4F)
    return report


def tick_cost(workdir: Path, mhz: float = 168.0) -> dict:
    """The host estimate: ``seg_update``'s instructions per tick under callgrind, at ``mhz`` [MHz]
    and one instruction per cycle."""
    if shutil.which("valgrind") is None:
        raise _firmware.FirmwareBuildError("valgrind is not installed (Debian: apt-get install valgrind)")
    driver = workdir / "tick_driver.c"
    driver.write_text(_TICK_DRIVER)
    exe = _firmware.build([*CORE, str(driver)], "tick_driver", shared=False)

    def instructions(arg: list) -> int:
        out = workdir / "callgrind.out"
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", str(exe), *arg],
                       capture_output=True, text=True, check=True)
        summary = [line for line in out.read_text().splitlines() if line.startswith("summary:")]
        return int(summary[0].split()[1])

    per_tick = (instructions(["many"]) - instructions([])) / (100000 - 1)
    return {"instructions_per_tick": round(per_tick, 1), "mhz": mhz, "estimated_us_at_1_ipc": round(per_tick / mhz, 3),
            "host_compiler": _firmware.compiler(), "mode": "x_d (inverse dynamics + MRAC), -O2 host build"}


def arm_tick_cost(mhz: float = 168.0) -> dict:
    """The tick's cost on the ARM build under QEMU (instructions exact, cycles from the Cortex-M4
    model), per scenario, at ``mhz`` [MHz]; and the share of the 1 ms tick [%]."""
    counted, model = _firmware.tick_instructions(), _firmware.tick_cycles()
    cpi, cpi_bound = model["cpi_max"], model["cpi_max_art_missing"]
    scenarios = {k: v for k, v in counted.items() if isinstance(v, dict)}
    worst_name = max((k for k in scenarios if k not in ("core_xd", "core_uc", "rx_byte")),
                     key=lambda k: scenarios[k]["max"])
    budget = mhz * 1e3  # cycles in one 1 ms tick

    def cycles(instructions: float) -> dict:
        c = instructions * cpi
        return {"instructions": round(instructions, 1), "cycles": round(c), "us": round(c / mhz, 2),
                "percent_of_tick": round(100 * c / budget, 2),
                "percent_of_tick_art_missing": round(100 * instructions * cpi_bound / budget, 2)}

    return {"method": "QEMU netduinoplus2 (STM32F405 model) -icount shift=0: TIM2 counts instructions; cycles = "
                      f"instructions x {cpi} (Cortex-M4 timing model of the worst ticks, ART hitting)",
            "mhz": mhz, "cpi": cpi, "cpi_mean": model["cpi_mean"], "cpi_art_missing": cpi_bound,
            "seg_update_xd": cycles(scenarios["core_xd"]["mean"]), "seg_update_uc": cycles(scenarios["core_uc"]["mean"]),
            "typical_tick_uc": cycles(scenarios["tick_uc"]["mean"]), "typical_tick_xd": cycles(scenarios["tick_xd"]["mean"]),
            "worst_tick": {"scenario": worst_name, **cycles(scenarios[worst_name]["max"])},
            "rx_interrupt_per_byte": cycles(scenarios["rx_byte"]["mean"]),
            "arm_cycles_per_tick": {"typical": round(scenarios["tick_uc"]["mean"] * cpi),
                                    "typical_xd": round(scenarios["tick_xd"]["mean"] * cpi),
                                    "worst": round(scenarios[worst_name]["max"] * cpi),
                                    "budget_10_percent": round(budget / 10)},
            "instructions": scenarios, "compiler": counted["compiler"], "flags": counted["flags"]}


def board_image_size() -> dict:
    """text/data/bss [bytes] of the netduinoplus2 segment image and its flags."""
    size = _firmware.image_size(_firmware.build_image("segment"))
    return {**size, "board": _firmware.BOARD, "flags": " ".join(_firmware.arm_flags())}


def telemetry_capacity(baud: float, batch: int = TELEMETRY_BATCH) -> dict:
    """Ticks per second of telemetry a line carries: a batch of ``batch`` ticks is a frame of
    40 + 24 batch bytes, COBS adds 1 per 254 and two delimiters; 10 bits per byte."""
    frame = 40 + 24 * batch
    line_bytes = frame + -(-frame // 254) + 2
    batches_per_s = baud / 10.0 / line_bytes
    return {"baud": baud, "batch_ticks": batch, "bytes_per_batch": line_bytes,
            "max_ticks_per_s": round(batches_per_s * batch, 1), "full_rate_fits": batches_per_s * batch >= 1000.0}


def link_round_trip(bauds=(115_200, 460_800, 1_000_000), queries: int = 100) -> list:
    from .._description import read_tentacle, resize
    from .._processes import stop_processes
    from ..deploy import start_bridges, start_sil_segments

    tentacle = resize(read_tentacle(None), 1, 0)
    results = []
    for baud in bauds:
        with tempfile.TemporaryDirectory() as tmp:
            procs, ports = start_sil_segments(tentacle, tmp)
            stop = threading.Event()
            try:
                with zenoh.open(transport.session_config(listen=["tcp/127.0.0.1:0"])) as session:
                    bridges, thread = start_bridges(session, tentacle.name, ports, stop, baud=baud)
                    try:
                        key = transport.segment_key(tentacle.name, 0, "config")
                        rtts = []
                        deadline = time.monotonic() + 20
                        while len(rtts) < queries and time.monotonic() < deadline:
                            t0 = time.perf_counter()
                            replies = list(session.get(key, timeout=1.0))
                            if replies and replies[0].ok is not None:
                                rtts.append((time.perf_counter() - t0) * 1e3)
                            else:
                                time.sleep(0.05)
                    finally:
                        stop.set()  # also on an error or Ctrl-C: the bridge thread must not outlive the session
                        thread.join(10)
            finally:
                stop_processes(procs)
        rtts = np.array(rtts)
        results.append({"baud": baud, "queries": int(rtts.size),
                        "config_round_trip_p50_ms": round(float(np.percentile(rtts, 50)), 3) if rtts.size else -1,
                        "config_round_trip_p99_ms": round(float(np.percentile(rtts, 99)), 3) if rtts.size else -1,
                        "line_time_ms": round(2 * (68 + 2 + 1) * 10 / baud * 1e3, 3)})
    return results


def bench_firmware() -> dict:
    """``tentacle bench firmware``: the Cortex-M4F size, the board image's size, the tick's cost on the
    ARM build (QEMU) and the host estimate (callgrind), and what a UART carries (telemetry capacity
    and config round trips per baud rate)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        report = {}
        for name, fn in (("size_cortex_m4f", lambda: cross_size(work)), ("board_image", board_image_size),
                         ("tick", arm_tick_cost), ("tick_host_callgrind", lambda: tick_cost(work))):
            try:
                report[name] = fn()
            except _firmware.FirmwareBuildError as exc:
                report[name] = {"error": str(exc).splitlines()[0]}
    if "arm_cycles_per_tick" in report["tick"]:  # the headline, beside the host estimate
        report["arm_cycles_per_tick"] = report["tick"]["arm_cycles_per_tick"]
    report["telemetry"] = [telemetry_capacity(b, k) for b in (115_200, 460_800, 1_000_000) for k in (10, 100)]
    report["link"] = link_round_trip()
    return report
