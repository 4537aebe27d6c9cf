"""benchmarks/profile_summary.py on a hand-written trace: busy time is the union of the kernel
intervals, idle is the rest of the span, kernels land in the right categories."""

import gzip
import os
import sys

import pytest
from jax.profiler import ProfileData

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from benchmarks import profile_summary  # noqa: E402

# gemm [1000, 11000) ns, fusion [13000, 15000), gemm [14000, 19000) (overlaps the fusion), and a
# host-plane event that must be ignored.
TRACE = """
planes {
  id: 1
  name: "/device:GPU:0"
  lines {
    id: 1
    name: "Stream #7(compute)"
    timestamp_ns: 1000
    events { metadata_id: 1 offset_ps: 0 duration_ps: 10000000 stats { metadata_id: 1 str_value: "dot.1" } }
    events { metadata_id: 2 offset_ps: 12000000 duration_ps: 2000000 }
    events { metadata_id: 1 offset_ps: 13000000 duration_ps: 5000000 }
  }
  lines { id: 2 name: "XLA Modules" timestamp_ns: 0 events { metadata_id: 3 offset_ps: 0 duration_ps: 99000000 } }
  event_metadata { key: 1 value { id: 1 name: "sm90_xmma_gemm_bf16bf16_tn" } }
  event_metadata { key: 2 value { id: 2 name: "loop_add_fusion" } }
  event_metadata { key: 3 value { id: 3 name: "jit_policy" } }
  stat_metadata { key: 1 value { id: 1 name: "hlo_op" } }
}
planes {
  id: 2
  name: "/host:CPU"
  lines { id: 1 name: "python" timestamp_ns: 0 events { metadata_id: 1 offset_ps: 0 duration_ps: 5000000000 } }
  event_metadata { key: 1 value { id: 1 name: "host_work" } }
}
"""


@pytest.mark.parametrize("gz", [False, True])
def test_summary_of_a_known_trace(tmp_path, gz):
    blob = ProfileData.text_proto_to_serialized_xspace(TRACE)
    path = tmp_path / ("t.xplane.pb.gz" if gz else "t.xplane.pb")
    with (gzip.open(path, "wb") if gz else open(path, "wb")) as f:
        f.write(blob)
    s = profile_summary.summarize(str(path), iterations=2)
    assert s["kernels_per_iter"] == 1.5
    assert s["span_us"] == pytest.approx(18.0 / 2)
    assert s["busy_us"] == pytest.approx(16.0 / 2)  # [1, 11) + [13, 19) us
    assert s["idle_us"] == pytest.approx(2.0 / 2)
    assert s["categories"]["gemm"]["us"] == pytest.approx(15.0 / 2)
    assert s["categories"]["fusion"]["us"] == pytest.approx(2.0 / 2)
    top = s["top"][0]
    assert top["category"] == "gemm" and top["hlo_op"] == "dot.1" and top["count"] == 1.0
    assert "kernels busy" in profile_summary.format_summary(s)


def test_trace_without_device_kernels_is_an_error(tmp_path):
    host_only = TRACE.split("planes {\n  id: 2")[0].replace('"/device:GPU:0"', '"/host:CPU"')
    path = tmp_path / "h.xplane.pb"
    path.write_bytes(ProfileData.text_proto_to_serialized_xspace(host_only))
    with pytest.raises(ValueError, match="no device kernel events"):
        profile_summary.summarize(str(path))
