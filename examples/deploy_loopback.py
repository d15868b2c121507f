"""Deploy on loopback from Python: two segment-node processes and a coordinator, then read the trace.

Each node (``tentacle segment``) runs its segment's 1 kHz MIT-rule loop on the simulated plant
of the description and speaks zenoh on 127.0.0.1; the coordinator, here in this process,
finds them by liveliness, sends inverse-dynamic setpoints at 100 Hz and appends their
telemetry to a trace in the schema ``tentacle fit`` reads. Every node is stopped by its PID.
Run: ``python examples/deploy_loopback.py [DURATION_S] [OUT_DIR]``.
"""

import sys
from pathlib import Path

import segment
import transport
from tentacle import deploy
from tentacle.internal import free_port, stop_processes

duration_s = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
out = Path(sys.argv[2] if len(sys.argv) > 2 else "tentacle-out/deploy-example")
out.mkdir(parents=True, exist_ok=True)
(out / "trace.csv").unlink(missing_ok=True)

endpoint = f"tcp/127.0.0.1:{free_port()}"
nodes = [deploy.start_process(deploy.node_command([i], endpoint, resize_to=2), out / f"node{i}.log") for i in (0, 1)]
try:
    report = deploy.run_coordinator(zenoh_options=transport.ZenohOptions(listen=(endpoint,)), resize_to=2,
                                    trajectory="knob", duration_s=duration_s, wait_timeout_s=60.0,
                                    trace_path=out / "trace.csv")
finally:
    stop_processes(nodes)

for row in report["segments"]:
    print(f"segment {row['segment']}: RMS(x - x_d) {row['rms_deg']:.2f} deg, {row['telemetry_frames']} telemetry frames")
trace = segment.read_trace(out / "trace.csv")
print(f"trace: {trace.t.size} samples of segments {sorted(set(trace.segment.tolist()))}")
