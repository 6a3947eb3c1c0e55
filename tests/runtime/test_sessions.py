"""Session creation: freed buffers go back to the OS (``SessionOptions.release_buffers``)."""

import subprocess
import sys

import pytest

from clon.runtime.sessions import SessionOptions

# Big buffers freed between small live ones: from glibc's heap they stay resident (the dynamic mmap
# threshold rises to the size of the first freed block); with a 1 MB threshold each one is unmapped.
PROGRAM = """
import sys
import numpy as np
import onnx
from onnx import helper, TensorProto
from clon.runtime.sessions import SessionOptions, make_session

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024

g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                      [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                      [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
make_session(model.SerializeToString(), SessionOptions(release_buffers=sys.argv[1] == "1"))
np.ones(2 << 20)  # a first 16 MB block, freed: this is what raises glibc's dynamic threshold
base = rss_mb()
big, small = [], []
for _ in range(40):
    big.append(np.ones(2 << 20))  # 16 MB each, touched
    small.append(np.ones(1000))
held = rss_mb()
del big
print(round(held - base), round(rss_mb() - base))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc and /proc are Linux-only")
def test_freed_tensors_are_returned_to_the_os():
    def run(flag):
        out = subprocess.run([sys.executable, "-c", PROGRAM, flag], capture_output=True, text=True, check=True).stdout
        return [int(v) for v in out.split()]

    held, after = run("1")
    assert held > 500 and after < 50, (held, after)  # 640 MB held, all of it returned
    assert SessionOptions().release_buffers
