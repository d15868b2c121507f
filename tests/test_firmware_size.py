"""The firmware on a Cortex-M4F: it cross-compiles with the firmware's flags and fits its budget."""

import shutil

import pytest

from tentacle.bench import cross_size, telemetry_capacity


@pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                    reason="no arm-none-eabi-gcc (.ci/run installs gcc-arm-none-eabi)")
def test_core_and_codec_cross_compile_within_8_kb_of_flash(tmp_path):
    report = cross_size(tmp_path)
    assert report["core"]["flash_bytes"] + report["codec"]["flash_bytes"] < 8 * 1024
    assert report["core"]["data"] == report["core"]["bss"] == 0  # no global state in the core
    ram = report["ram_per_segment"]
    assert ram["ctrl"] + ram["rx"] < 512  # the control state of one segment
    assert ram["bytes"] == sum(v for k, v in ram.items() if k != "bytes")


def test_telemetry_capacity_of_a_line():
    slow, fast = telemetry_capacity(115_200), telemetry_capacity(1_000_000)
    assert slow["bytes_per_batch"] == 40 + 240 + 2 + 2 and not slow["full_rate_fits"]
    assert fast["full_rate_fits"] and fast["max_ticks_per_s"] == pytest.approx(1_000_000 / 10 / 284 * 10, rel=1e-3)
