"""device=...: checked before any work, with what to do; nothing left behind on failure."""

import subprocess
import sys

import pytest
import torch

from erl.run.devices import resolve_device

NO_CUDA = not torch.cuda.is_available()


def test_cpu_and_garbage():
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="device='gpu' is not a device; use cpu, cuda or cuda:N"):
        resolve_device("gpu")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a CUDA GPU")
def test_cuda_without_a_gpu_says_how_to_install_one():
    expect = "built without CUDA: install a CUDA build" if torch.version.cuda is None else "sees no CUDA GPU"
    with pytest.raises(ValueError, match=expect):
        resolve_device("cuda")


@pytest.mark.skipif(NO_CUDA, reason="needs a CUDA GPU (none visible to PyTorch here)")
def test_cuda_index_beyond_the_gpus():
    n = torch.cuda.device_count()
    assert resolve_device("cuda:0").type == "cuda"
    with pytest.raises(ValueError, match=f"has {n} CUDA GPU"):
        resolve_device(f"cuda:{n}")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a CUDA GPU")
def test_cli_fails_before_work_and_leaves_no_run_dir(tmp_path):
    run = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "erl.train", "device=cuda", f"hydra.run.dir={run}"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "device='cuda'" in res.stderr
    assert not run.exists()
