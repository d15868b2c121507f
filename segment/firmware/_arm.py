"""The firmware on a Cortex-M4F board: its images built with ``arm-none-eabi-gcc``, run in QEMU.

The board is ``segment/firmware/boards/netduinoplus2/`` (an STM32F405, Cortex-M4F at 168 MHz,
QEMU's ``netduinoplus2`` machine; ``docs/firmware.md`` has the port). :func:`build_image` links
one of its images with the firmware's warning flags (:data:`WARNINGS`) and :data:`ARM_FLAGS`,
cached like :func:`build`; :func:`image_size` reads its text, data and bss [bytes].

* ``segment``: the segment firmware (``main.c``): USART1 with the wire protocol in COBS, the
  1 kHz SysTick tick (``seg_app``), the plant stand-in behind the sensor and valve hooks.
  :func:`boot_segment` boots it in QEMU with its UART on a pty (``tentacle bridge`` opens it as
  it opens ``/dev/ttyUSB0``).
* ``replay``: recorded readings and setpoints through ``seg_update``; :func:`replay_on_arm`.
* ``bench``: the tick's cost in instructions, counted by QEMU's ``-icount`` (:func:`tick_instructions`),
  and in Cortex-M4 cycles by a model of the executed instructions (:func:`tick_cycles`); and the
  board's receive path fed from a file (:func:`feed_frames`).

The board takes its settings on the semihosting command line (QEMU ``-append``), as
:func:`board_words` writes them: ``host/seg_sil.c``'s keys, each value the bits of a double.
A machine without the tools gets one line naming what to install (:data:`INSTALL_HINT`), as a
:class:`FirmwareBuildError`.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ._build import FIRMWARE_DIR, WARNINGS, FirmwareBuildError, cached_build

#: The board the images are built for, and its QEMU machine.
BOARD = "netduinoplus2"
QEMU_MACHINE = "netduinoplus2"
BOARDS_DIR = FIRMWARE_DIR / "boards"
#: The core clock the tick's cost is stated at [MHz] (STM32F405/407 on its PLL; QEMU's model too).
CORE_MHZ = 168.0
#: Target and code generation: Cortex-M4F, hard float, and -ffp-contract=off so that no
#: multiply-add is fused (the results stay those of the host build and the Python loop).
CORTEX_M4F = ("-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb")
ARM_FLAGS = (*CORTEX_M4F, "-O2", "-g", "-ffp-contract=off", "-ffunction-sections", "-fdata-sections")
#: Freestanding link: the board's start-up code, no C library start-up, no heap (newlib supplies
#: memcpy/memset only; anything that needs _sbrk or syscalls fails to link).
LINK_FLAGS = ("-nostartfiles", "-nostdlib", "-Wl,--gc-sections")
LINK_LIBS = ("-lc", "-lgcc")
CORE = ("seg_ctrl.c", "seg_wire.c", "seg_cobs.c")
#: Each image's sources, relative to ``segment/firmware/`` (``{board}`` is the board's folder).
IMAGES = {
    "segment": ("boards/{board}/startup.c", "boards/{board}/board.c", "boards/{board}/main.c",
                "boards/{board}/semihost.c", "boards/{board}/sensor_valves.c", "boards/seg_app.c",
                "boards/seg_plant.c", *CORE),
    "replay": ("boards/{board}/startup.c", "boards/{board}/replay.c", "boards/{board}/semihost.c", "seg_ctrl.c"),
    "bench": ("boards/{board}/startup.c", "boards/{board}/board.c", "boards/{board}/bench.c",
              "boards/{board}/semihost.c", "boards/seg_app.c", "boards/seg_plant.c", *CORE),
}
#: What a machine needs for the board images and their tests (Debian package names).
INSTALL_HINT = "apt-get install qemu-system-arm gcc-arm-none-eabi libnewlib-arm-none-eabi"
#: QEMU's flags for deterministic instruction counting: 1 ns of virtual time per instruction.
ICOUNT = ("-icount", "shift=0,align=off,sleep=off")
#: Counters in the board's diagnostics frames (``SEG_APP_N_COUNTERS`` of ``boards/seg_board.h``).
N_COUNTERS = 28
#: Cycles a taken branch adds on a Cortex-M4 (pipeline refill, 1-3: the TRM's P) and the flash
#: wait states of an STM32F4 at 168 MHz (5, hidden by the ART accelerator when it hits).
BRANCH_REFILL, FLASH_WAIT_STATES = 2, 5


def arm_tool(name: str = "gcc") -> str:
    """The path of ``arm-none-eabi-<name>``; :class:`FirmwareBuildError` naming the packages if missing."""
    path = shutil.which(f"arm-none-eabi-{name}")
    if path is None:
        raise FirmwareBuildError(f"arm-none-eabi-{name} not found: the board images need {INSTALL_HINT}")
    return path


def qemu_system_arm() -> str:
    """The path of ``qemu-system-arm``; :class:`FirmwareBuildError` naming the packages if missing."""
    path = shutil.which("qemu-system-arm")
    if path is None:
        raise FirmwareBuildError(f"qemu-system-arm not found: running the board images needs {INSTALL_HINT}")
    return path


def missing_tools() -> str | None:
    """None when this machine builds and runs the board images (the ARM toolchain and QEMU are on
    ``PATH``), else the one line that names what to install (:data:`INSTALL_HINT`)."""
    try:
        for tool in ("gcc", "size", "nm"):
            arm_tool(tool)
        qemu_system_arm()
    except FirmwareBuildError as exc:
        return str(exc)
    return None


def image_sources(image: str = "segment", board: str = BOARD) -> list[Path]:
    """The C sources of ``image`` (one of :data:`IMAGES`) for ``board``."""
    if image not in IMAGES:
        raise ValueError(f"unknown image {image!r}; choose one of {sorted(IMAGES)}")
    return [FIRMWARE_DIR / s.format(board=board) for s in IMAGES[image]]


def build_image(image: str = "segment", board: str = BOARD, extra_flags: Sequence[str] = ()) -> Path:
    """Compile and link ``image`` for ``board`` with the firmware's flags; returns the ELF's path.

    Cached by a hash of the sources, headers, linker script and flags (in :func:`build_dir`).
    Raises :class:`FirmwareBuildError` with the compiler's message, or naming the packages to install.
    """
    cc = arm_tool("gcc")
    board_dir = BOARDS_DIR / board
    scripts = sorted(board_dir.glob("*.ld"))
    if not board_dir.is_dir() or len(scripts) != 1:
        raise FirmwareBuildError(f"no board {board!r} with one linker script in {BOARDS_DIR}")
    sources = image_sources(image, board)
    includes = [f"-I{FIRMWARE_DIR}", f"-I{BOARDS_DIR}", f"-I{board_dir}"]
    flags = [*WARNINGS, *ARM_FLAGS, *extra_flags, *includes]
    headers = [*FIRMWARE_DIR.glob("*.h"), *BOARDS_DIR.glob("*.h"), *board_dir.glob("*.h")]
    cmd = [cc, *flags, *LINK_FLAGS, "-T", str(scripts[0]), "-o", "{out}", *map(str, sources), *LINK_LIBS]
    return cached_build(f"{board}-{image}.elf", [*sources, *sorted(headers), scripts[0], " ".join(cmd)], cmd)


def arm_flags() -> list[str]:
    """Every compiler flag of the board images: :data:`WARNINGS` then :data:`ARM_FLAGS`."""
    return [*WARNINGS, *ARM_FLAGS]


def symbols(elf) -> dict:
    """An image's symbols and their addresses (``arm-none-eabi-nm``)."""
    out = subprocess.run([arm_tool("nm"), str(elf)], capture_output=True, text=True, check=True).stdout
    return {parts[2]: int(parts[0], 16) for parts in (line.split() for line in out.splitlines()) if len(parts) == 3}


def image_size(elf) -> dict:
    """``arm-none-eabi-size`` of an image: text, data, bss [bytes], flash (text + data) and static RAM
    (data + bss; the stack comes on top)."""
    out = subprocess.run([arm_tool("size"), str(elf)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.strip().splitlines()[-1].split()[:3])
    return {"text": text, "data": data, "bss": bss, "flash_bytes": text + data, "ram_bytes": data + bss}


def board_words(values: Mapping[str, float]) -> list[str]:
    """The board's command-line words: ``key=0x<the 16 hex digits of the value as an IEEE double>``
    (exact, and parsed on the board without a C library)."""
    words = []
    for key, value in values.items():
        if not re.fullmatch(r"[a-z_0-9]+", key):
            raise ValueError(f"bad setting name {key!r}")
        words.append(f"{key}=0x{struct.unpack('<Q', struct.pack('<d', float(value)))[0]:016x}")
    return words


def words_from_args(args: Sequence[str]) -> list[str]:
    """:func:`board_words` of ``host/seg_sil.c`` style ``key=value`` arguments (``tentacle.deploy.firmware_args``)."""
    return board_words({k: float(v) for k, v in (a.split("=", 1) for a in args)})


def qemu_command(elf, words: Sequence[str] = (), *, serial: str = "null", icount: bool = False,
                 extra: Sequence[str] = ()) -> list[str]:
    """The ``qemu-system-arm`` command that boots ``elf`` on the board with semihosting on (the
    board's log goes to QEMU's stderr): ``words`` are its command line, ``serial`` the USART1
    backend (``null``, ``file:PATH``, ``chardev:ID``, ...), ``icount`` counts instructions
    (virtual time = 1 ns per instruction), ``extra`` goes before the image (chardev definitions)."""
    cmd = [qemu_system_arm(), "-M", QEMU_MACHINE, "-nographic", "-monitor", "none", "-nodefaults", *extra,
           "-serial", serial, "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)]
    if words:
        cmd += ["-append", " ".join(words)]
    if icount:
        cmd += list(ICOUNT)
    return cmd


def run_image(elf, words: Sequence[str] = (), *, icount: bool = True, timeout: float = 120.0) -> str:
    """Run an image that ends by itself (replay, bench) and return its semihosting output;
    :class:`FirmwareBuildError` when it fails or does not end within ``timeout`` [s]."""
    cmd = qemu_command(elf, words, icount=icount)
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise FirmwareBuildError(f"{Path(elf).name} did not finish within {timeout} s under QEMU") from exc
    if result.returncode != 0:
        raise FirmwareBuildError(f"{Path(elf).name} failed under QEMU (status {result.returncode}):\n"
                                 f"{result.stderr.strip()}")
    return result.stderr + result.stdout


#: The niceness QEMU runs the board at (below 0: ahead of the host's tools; needs CAP_SYS_NICE).
BOARD_NICENESS = -10


def boot_segment(elf, words: Sequence[str], log_path, wrap=None, niceness: int | None = BOARD_NICENESS,
                 **popen) -> tuple:
    """Boot the segment image in QEMU with USART1 on a new pty; returns ``(process, pty path)``.

    The pty's master goes to QEMU as a serial device (``-add-fd`` and a ``serial`` chardev: it
    reads whenever the board can take a byte; QEMU's own ``pty`` backend would notice a reopened
    port only on a once-a-second check, and hold what the bridge sends meanwhile). Nothing holds
    the slave until a :class:`transport.SerialBridge` opens its path, so closing the bridge's
    port really is pulling the cable. The board's log (semihosting) and QEMU's messages go to
    ``log_path``. ``wrap``: a function of the command that returns the command to run (a
    launcher); ``popen``: more :class:`subprocess.Popen` arguments (``start_new_session``).
    ``niceness``: QEMU runs under ``nice -n`` (:data:`BOARD_NICENESS`: a real board has its core
    to itself, and an emulator that waits for a host CPU behind the bridge and the coordinator
    merges SysTick interrupts; without the privilege ``nice`` says so in the log and runs it at
    the normal priority; None: as the caller runs). Raises :class:`FirmwareBuildError` when the
    board stops at once (settings it refuses).
    """
    import tty

    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        path = os.ttyname(slave)
    finally:
        os.close(slave)
    try:
        chardev = ["-add-fd", f"fd={master},set=1", "-chardev", "serial,id=line,path=/dev/fdset/1"]
        cmd = qemu_command(elf, words, serial="chardev:line", extra=chardev)
        if niceness is not None and shutil.which("nice"):
            cmd = ["nice", "-n", str(int(niceness)), *cmd]
        cmd = wrap(cmd) if wrap is not None else cmd
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    pass_fds=[master], **popen)
    finally:
        os.close(master)
    try:
        proc.wait(0.2)  # a board that refuses its settings stops at once
    except subprocess.TimeoutExpired:
        return proc, path
    raise FirmwareBuildError(f"the board stopped with status {proc.returncode}: "
                             f"{Path(log_path).read_text(errors='replace').strip()[-500:]}")


#: replay.c's file formats.
_REPLAY_MAGIC, _REPLAY_VERSION = 0x52474553, 1
_RECORD = np.dtype([("x", "<f4"), ("offers", "<u4"), ("value0", "<f4"), ("seq0", "<u4"), ("value1", "<f4"),
                    ("seq1", "<u4")])
#: One tick of the replay's output: ``seg_output_t`` (tick, flags, then the node's sample row).
OUTPUT = np.dtype([("tick", "<u4"), ("flags", "<u4"), ("x", "<f4"), ("x_m", "<f4"), ("v_m", "<f4"),
                   ("theta", "<f4"), ("u_c", "<f4"), ("duty", "<f4")])


def replay_on_arm(params: Sequence, x, offers: Sequence[Mapping[int, Sequence[tuple]]],
                  timeout: float = 300.0) -> np.ndarray:
    """Replay readings and setpoints through ``seg_update`` as built for the board, in QEMU.

    Args:
        params: per case, a ``seg_params_t`` (:func:`segment.firmware.seg_params`, 84 bytes).
        x: ``(cases, ticks)`` readings [rad] (float32, NaN and inf allowed).
        offers: per case, ``{tick: [(value, seq), ...]}``: the setpoints offered before that tick, in
            order (at most two per tick).

    Returns:
        ``(cases, ticks)`` records of :data:`OUTPUT` (``seg_output_t`` per tick).
    """
    x = np.asarray(x, np.float32)
    cases, ticks = x.shape
    if len(params) != cases or len(offers) != cases:
        raise ValueError("one params and one offers entry per case")
    elf = build_image("replay")
    with tempfile.TemporaryDirectory(prefix="seg-replay-") as tmp:
        src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        with open(src, "wb") as f:
            f.write(struct.pack("<4I", _REPLAY_MAGIC, _REPLAY_VERSION, cases, ticks))
            for c in range(cases):
                blob = bytes(params[c])
                if len(blob) != 84:
                    raise ValueError(f"params[{c}] is {len(blob)} bytes, not a seg_params_t (84)")
                rec = np.zeros(ticks, _RECORD)
                rec["x"] = x[c]
                for k, items in offers[c].items():
                    if not 0 <= k < ticks or len(items) > 2:
                        raise ValueError(f"case {c}: offers at tick {k} must be within the run and at most two")
                    rec["offers"][k] = len(items)
                    for j, (value, seq) in enumerate(items):
                        rec[f"value{j}"][k], rec[f"seq{j}"][k] = value, int(seq) & 0xFFFFFFFF
                f.write(blob)
                f.write(rec.tobytes())
        run_image(elf, [f"in={src}", f"out={dst}"], icount=False, timeout=timeout)
        out = np.fromfile(dst, OUTPUT)
    if out.size != cases * ticks:
        raise FirmwareBuildError(f"the replay wrote {out.size} ticks, expected {cases * ticks}")
    return out.reshape(cases, ticks)


def feed_frames(frames: Sequence[bytes], segment_id: int, timeout: float = 120.0) -> dict:
    """Frames through the board's receive path as built for the board, in QEMU, without the
    USART register: each frame COBS-encoded between delimiters, every byte through
    ``board_rx_push`` as the receive interrupt takes it, the tick draining the queue (the bench
    image's ``feed`` run; a fresh board of segment ``segment_id``, u_c mode, waiting).

    Returns ``counters`` (the diagnostics counters, :data:`N_COUNTERS` of them), ``applied``
    (setpoints applied), ``ever_set``, ``trips``, ``config_refused`` and ``answers`` (config
    queries answered or dropped).
    """
    from ._wire import cobs_encode

    elf = build_image("bench")
    with tempfile.TemporaryDirectory(prefix="seg-feed-") as tmp:
        src = Path(tmp) / "frames.bin"
        src.write_bytes(b"".join(b"\0" + cobs_encode(f) + b"\0" for f in frames))
        out = run_image(elf, [f"feed={src}", f"segment={int(segment_id)}"], icount=False, timeout=timeout)
    counters = re.search(r"^counters((?: \d+)+)$", out, re.M)
    state = re.search(r"^state (\d+) (\d+) (\d+) (\d+) (\d+)$", out, re.M)
    if counters is None or state is None:
        raise FirmwareBuildError(f"the bench image's feed run printed no counters:\n{out[-500:]}")
    applied, ever_set, trips, refused, answers = (int(v) for v in state.groups())
    return {"counters": [int(v) for v in counters.group(1).split()], "applied": applied, "ever_set": ever_set,
            "trips": trips, "config_refused": refused, "answers": answers}


_BENCH_LINE = re.compile(r"^(\w+) (\d+)\.(\d) (\d+) (\d+)$", re.M)


def tick_instructions(timeout: float = 120.0) -> dict:
    """Run the bench image under QEMU ``-icount`` (:data:`ICOUNT`): instructions per tick, exact.

    Returns ``{scenario: {"mean": ..., "max": ..., "ticks": n}}`` for the scenarios of
    ``boards/netduinoplus2/bench.c`` (``core_xd``: ``seg_update`` alone, as the host callgrind
    driver runs it; ``tick_uc``/``tick_xd``: the board's tick with a setpoint every 10 ticks and
    telemetry; ``worst_*``: every tick receives a setpoint and a config query; ...), with
    ``"compiler"`` and ``"flags"``.
    """
    out = run_image(build_image("bench"), icount=True, timeout=timeout)
    result = {m.group(1): {"mean": float(f"{m.group(2)}.{m.group(3)}"), "max": int(m.group(4)),
                           "ticks": int(m.group(5))} for m in _BENCH_LINE.finditer(out)}
    if "core_xd" not in result or "worst_write_xd" not in result:
        raise FirmwareBuildError(f"the bench image's output is not what bench.c prints:\n{out[-500:]}")
    result["compiler"] = subprocess.run([arm_tool("gcc"), "--version"], capture_output=True,
                                        text=True).stdout.splitlines()[0]
    result["flags"] = " ".join(ARM_FLAGS)
    return result


_IN_LINE = re.compile(r"^0x([0-9a-f]+):\s+((?:[0-9a-f]{4} )+)\s*(\S+)\s*(.*)$")
_TRACE_PC = re.compile(r"^Trace \d+: \S+ \[[0-9a-f]+/([0-9a-f]+)/")
_CONDITIONS = ("eq", "ne", "cs", "hs", "cc", "lo", "mi", "pl", "vs", "vc", "hi", "ls", "ge", "lt", "gt", "le", "al")
_LOAD_STORE = {"ldr", "ldrb", "ldrh", "ldrsb", "ldrsh", "ldrex", "str", "strb", "strh", "strex", "vldr", "vstr"}
_MULTIPLE = {"ldm", "ldmia", "ldmdb", "stm", "stmia", "stmdb", "push", "pop", "vldm", "vldmia", "vstm", "vstmia",
             "vstmdb", "vpush", "vpop"}
_BRANCHES = {"b", "bl", "bx", "blx", "cbz", "cbnz", "tbb", "tbh"}
_FIXED = {"ldrd": 3, "strd": 3, "sdiv": 12, "udiv": 12, "vdiv": 14, "vsqrt": 14, "vmla": 3, "vmls": 3, "vnmla": 3,
          "vnmls": 3, "vfma": 3, "vfms": 3, "vfnma": 3, "vfnms": 3, "dsb": 4, "dmb": 4, "isb": 4}
_KNOWN = sorted(_LOAD_STORE | _MULTIPLE | _BRANCHES | set(_FIXED) | {"vmov", "it", "ite", "itt", "itee", "itte",
                                                                   "ittt", "iteee", "mov", "add", "sub", "bic"},
                key=len, reverse=True)


def _base(mnemonic: str) -> str:
    """``ldr.w`` -> ``ldr``, ``vmul.f32`` -> ``vmul``, ``bne`` -> ``b``, ``movlo`` -> ``mov``."""
    m = mnemonic.split(".")[0]
    if m in _KNOWN:
        return m
    for cond in _CONDITIONS:
        if m.endswith(cond) and m[:-2] in _KNOWN:
            return m[:-2]
    return m


def _cycles(mnemonic: str, ops: str, taken: bool, after_load_store: bool, refill: int) -> int:
    """Cortex-M4 cycles of one executed instruction (the TRM's table of instruction timings)."""
    base = _base(mnemonic)
    writes_pc = re.match(r"^pc\b", ops) is not None or (base in ("pop", "ldm", "ldmia") and "pc" in ops)
    if base in _LOAD_STORE:
        return (1 if after_load_store else 2) + (refill if writes_pc else 0)
    if base in _MULTIPLE:
        return 1 + ops.count(",") + 1 + (refill if writes_pc else 0)
    if base in _BRANCHES:
        return (2 if base in ("tbb", "tbh") else 1) + (refill if taken or base in ("bl", "bx", "blx") else 0)
    if base == "vmov" and ops.count(",") >= 2:
        return 2
    return _FIXED.get(base, 1) + (refill if writes_pc else 0)


def tick_cycles(timeout: float = 120.0) -> dict:
    """A cycle model of the worst ticks: the bench image's ``trace`` run (20 ticks that each
    receive a setpoint and a config write, x_d mode, telemetry every 10), every executed
    translation block logged by QEMU (``-d exec,in_asm,nochain``), each executed instruction
    weighted by the Cortex-M4's timings (1 cycle, loads and stores 2 or 1 when pipelined,
    LDM/STM/PUSH/POP 1 + N, VDIV 14, SDIV/UDIV 12 at most, a taken branch 1 + P with
    P = :data:`BRANCH_REFILL`), code from flash with the ART accelerator hitting.

    Returns per traced tick ``instructions`` and ``cycles``, the cycles per instruction
    (``cpi_mean``, ``cpi_max``), and ``cpi_max_art_missing``: every taken branch also waiting
    :data:`FLASH_WAIT_STATES` (the ART missing each time: a bound, not an estimate).
    """
    elf = build_image("bench")
    with tempfile.TemporaryDirectory(prefix="seg-trace-") as tmp:
        log = Path(tmp) / "trace.log"
        cmd = [*qemu_command(elf, ["trace"]), "-d", "in_asm,exec,nochain", "-D", str(log)]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
        if result.returncode != 0:
            raise FirmwareBuildError(f"the bench image's trace run failed:\n{result.stderr.strip()}")
        lines = log.read_text().splitlines()
    blocks, block, executed = {}, None, []
    for line in lines:
        if line.startswith("IN:"):
            block = []
        elif block is not None and (m := _IN_LINE.match(line)):
            block.append((int(m.group(1), 16), len(m.group(2).split()) * 2, m.group(3), m.group(4)))
        elif (m := _TRACE_PC.match(line)):
            if block:
                blocks[block[0][0]] = block
            block = None
            executed.append(int(m.group(1), 16))
    marks = symbols(elf)
    begin, end = marks["bench_mark_begin"], marks["bench_mark_end"]
    ticks, inside = [], False
    for k, pc in enumerate(executed):
        if pc == begin:
            inside, tick = True, {"instructions": 0, "cycles": 0, "cycles_art_missing": 0}
            continue
        if pc == end and inside:
            inside = False
            ticks.append(tick)
            continue
        if not inside or pc not in blocks:
            continue
        after = False
        for j, (addr, size, mnemonic, ops) in enumerate(blocks[pc]):
            last = j == len(blocks[pc]) - 1
            taken = last and k + 1 < len(executed) and executed[k + 1] != addr + size
            tick["instructions"] += 1
            tick["cycles"] += _cycles(mnemonic, ops, taken, after, BRANCH_REFILL)
            tick["cycles_art_missing"] += _cycles(mnemonic, ops, taken, after, BRANCH_REFILL + FLASH_WAIT_STATES)
            after = _base(mnemonic) in _LOAD_STORE
    if not ticks:
        raise FirmwareBuildError("the trace holds no marked tick")
    cpi = [t["cycles"] / t["instructions"] for t in ticks]
    return {"ticks": ticks, "cpi_mean": round(sum(t["cycles"] for t in ticks) / sum(t["instructions"] for t in ticks), 3),
            "cpi_max": round(max(cpi), 3),
            "cpi_max_art_missing": round(max(t["cycles_art_missing"] / t["instructions"] for t in ticks), 3),
            "max_cycles": max(t["cycles"] for t in ticks), "max_instructions": max(t["instructions"] for t in ticks),
            "branch_refill": BRANCH_REFILL, "flash_wait_states": FLASH_WAIT_STATES}
