"""Building the C99 firmware core (``segment/firmware/``) for the host, for parity tests and SIL.

:func:`build` compiles C sources from ``segment/firmware/`` into a shared library (for ctypes)
or an executable, with the firmware's warning flags (``-std=c99 -Wall -Wextra -Werror
-Wconversion -pedantic``), optionally under AddressSanitizer and UndefinedBehaviorSanitizer.
Outputs are cached by a hash of the sources and flags, in ``$TENTACLE_BUILD_DIR`` or
``~/.cache/tentacle/firmware``. A missing compiler or a failed build raises
:class:`FirmwareBuildError` with the compiler's message.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

FIRMWARE_DIR = Path(__file__).resolve().parent
#: The firmware's warning and language flags: every build, host or target, uses them.
WARNINGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-pedantic")
SANITIZERS = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer")


class FirmwareBuildError(RuntimeError):
    """The C compiler is missing or rejected the firmware; the message has its output."""


def compiler() -> str:
    """The host C compiler: ``$CC``, else ``cc``, ``gcc`` or ``clang``."""
    for candidate in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if candidate and shutil.which(candidate):
            return candidate
    raise FirmwareBuildError("no C compiler found (set CC, or install gcc)")


def build_dir() -> Path:
    """Where builds are cached: ``$TENTACLE_BUILD_DIR``, else ``~/.cache/tentacle/firmware``."""
    return Path(os.environ.get("TENTACLE_BUILD_DIR") or Path.home() / ".cache" / "tentacle" / "firmware")


def build(sources, name: str, *, shared: bool = True, sanitize: bool = False, extra_flags=()) -> Path:
    """Compile ``sources`` (names in ``segment/firmware/`` or paths) into ``name``; returns its path.

    ``shared``: a ``.so`` for ctypes (``-fPIC -shared``), else an executable. ``sanitize``:
    ASan + UBSan (a shared library then needs the sanitizer runtime preloaded; executables do not).
    """
    paths = [Path(s) if Path(s).is_absolute() else FIRMWARE_DIR / s for s in sources]
    cc = compiler()
    flags = [*WARNINGS, "-O2", "-g", f"-I{FIRMWARE_DIR}", *extra_flags]
    if sanitize:
        flags += SANITIZERS
    if shared:
        flags += ["-fPIC", "-shared"]
    cmd = [cc, *flags, "-o", "{out}", *map(str, paths), "-lm"]
    return cached_build(f"{name}{'.so' if shared else ''}", [*paths, *sorted(FIRMWARE_DIR.glob("*.h")),
                                                               " ".join([cc, *flags])], cmd)


def cached_build(name: str, inputs, cmd) -> Path:
    """Run the compile-and-link command ``cmd`` (its ``"{out}"`` word the output path) unless
    its output is cached: ``name`` with a hash of ``inputs`` (paths, hashed with their content,
    and strings, the flags) in :func:`build_dir`. Returns the output's path; a failed command
    raises :class:`FirmwareBuildError` with the compiler's message."""
    digest = hashlib.sha256()
    for item in inputs:
        if isinstance(item, Path):
            digest.update(item.name.encode())
            digest.update(item.read_bytes())
        else:
            digest.update(item.encode())
    stem, dot, suffix = name.partition(".")
    out_dir = build_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{stem}-{digest.hexdigest()[:16]}{dot}{suffix}"
    if out.exists():
        return out
    tmp = out.with_name(out.name + f".{os.getpid()}.part")
    cmd = [str(tmp) if word == "{out}" else word for word in cmd]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise FirmwareBuildError(f"{' '.join(cmd)}\n{result.stderr}")
    tmp.replace(out)  # atomic: parallel test workers may build the same output
    return out
