"""scripts/setup.sh decides the Vulkan setup from the GPU device and the Mesa version (fake system tools).

The ICD files on the machine running the tests do not matter (the project machines have Debian Mesa's
intel_icd/radeon_icd files and no GPU, which the old file-name check took for a GPU driver).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SETUP = Path(__file__).resolve().parents[2] / "scripts" / "setup.sh"
pytestmark = pytest.mark.skipif(shutil.which("dpkg") is None, reason="needs dpkg (Debian) for version comparison")


def _plan(tmp_path, *, mesa=None, libvulkan="1.3.239-1", nvidia_smi=None, vulkan_summary=None, dev_nvidia=False):
    bin_dir, dev_dir = tmp_path / "bin", tmp_path / "dev"
    bin_dir.mkdir()
    dev_dir.mkdir()
    versions = {"mesa-vulkan-drivers": mesa, "libvulkan1": libvulkan}
    cases = "".join(f'  {k}) echo "install ok installed {v}";;\n' for k, v in versions.items() if v)
    tools = {"dpkg-query": f'#!/bin/sh\nfor a; do p=$a; done\ncase "$p" in\n{cases}  *) exit 1;;\nesac\n'}
    if nvidia_smi is not None:
        tools["nvidia-smi"] = f"#!/bin/sh\nprintf '%s\\n' '{nvidia_smi}'\n"
    if vulkan_summary is not None:
        tools["vulkaninfo"] = f"#!/bin/sh\nprintf '%s\\n' '{vulkan_summary}'\n"
    for name, text in tools.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    if dev_nvidia:
        (dev_dir / "nvidia0").write_text("")
    env = dict(os.environ, PATH=f"{bin_dir}:/usr/bin:/bin", FVLA_DEV_DIR=str(dev_dir))
    out = subprocess.run(
        ["bash", "-c", f"source {SETUP}; vulkan_plan"], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_debian_mesa_22_without_gpu_is_upgraded(tmp_path):
    assert _plan(tmp_path, mesa="22.3.6-1+deb12u1") == "install: 22.3.6-1+deb12u1"


def test_backported_mesa_is_kept_on_reruns(tmp_path):
    assert _plan(tmp_path, mesa="25.0.7-2~bpo12+1") == "mesa-ok: 25.0.7-2~bpo12+1"


def test_no_mesa_at_all_is_installed(tmp_path):
    assert _plan(tmp_path, mesa=None) == "install: none"


def test_new_mesa_without_the_vulkan_loader_is_installed(tmp_path):
    assert _plan(tmp_path, mesa="25.0.7", libvulkan=None) == "install: 25.0.7"


def test_gpu_is_found_by_its_device(tmp_path):
    for i, kw in enumerate(
        [
            dict(nvidia_smi="GPU 0: NVIDIA H100 80GB HBM3 (UUID: GPU-1)"),
            dict(dev_nvidia=True),
            dict(vulkan_summary="deviceType = PHYSICAL_DEVICE_TYPE_DISCRETE_GPU"),
        ]
    ):
        (tmp_path / str(i)).mkdir()
        assert _plan(tmp_path / str(i), mesa="22.3.6", **kw).startswith("gpu: ")


def test_a_cpu_vulkan_device_is_not_a_gpu(tmp_path):
    summary = "deviceType = PHYSICAL_DEVICE_TYPE_CPU\ndeviceName = llvmpipe (LLVM 15.0.6, 256 bits)"
    assert _plan(tmp_path, mesa="22.3.6", vulkan_summary=summary, nvidia_smi="") == "install: 22.3.6"
