"""onnxruntime session creation with execution-provider preference and CPU fallback."""
from __future__ import annotations

import logging
from pathlib import Path

from .bundle import BundleError

log = logging.getLogger("arborseg.infer")

#: tried in this order; what the installed onnxruntime lacks is skipped
PREFERRED = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


#: graph optimisation levels by name: "all" fuses QDQ pairs into int8 kernels; "basic" and
#: "disabled" run the graph as written (numerically faithful on every CPU, slower)
OPTIMIZATION = {"all": "ORT_ENABLE_ALL", "basic": "ORT_ENABLE_BASIC", "disabled": "ORT_DISABLE_ALL"}


def create_session(onnx_path: Path, providers: list[str] | None = None, threads: int = 2, spin: bool = False,
                   optimization: str = "all"):
    """Returns (session, providers actually in use). Raises BundleError on a corrupt model.

    ``spin``: let idle intra-op threads busy-wait for the next call. Off by default: on the
    companion computer's few cores a spinning worker takes the core that cleanup, HHA and the
    sinks need between two network calls (whole graph with 2 threads: 0.5-2 fps more without, in
    two pairs of runs on the 2-core machine).
    """
    import onnxruntime as ort

    wanted = list(providers or PREFERRED)
    available = ort.get_available_providers()
    use = [p for p in wanted if p in available]
    if "CPUExecutionProvider" not in use:
        use.append("CPUExecutionProvider")  # always keep a provider that works
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, OPTIMIZATION[optimization])
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    try:
        sess = ort.InferenceSession(str(onnx_path), sess_options=opts, providers=use)
    except Exception as exc:  # onnxruntime raises its own exception types for a bad file
        detail = " ".join(str(exc).split())[:300]  # one line: onnxruntime's messages carry newlines
        raise BundleError(f"{onnx_path}: cannot load the ONNX model ({type(exc).__name__}: {detail})") from None
    active = sess.get_providers()
    skipped = [p for p in wanted if p not in active]
    if skipped and skipped != ["CPUExecutionProvider"]:
        log.info("execution providers not available here: %s; running on %s", ", ".join(skipped), ", ".join(active))
    return sess, active
