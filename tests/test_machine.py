import json
import shutil
import subprocess

import pytest
import torch

from fvla_rl.machine import machine_info


def test_machine_info_names_this_cpu_and_torch_as_a_second_route_reads_them():
    info = machine_info()
    json.dumps(info)  # written as JSON beside every run and result
    assert info["torch"] == torch.__version__ and info["torch_threads"] == torch.get_num_threads()
    assert info["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["cuda"] is None or isinstance(info["cuda"], str)
    if shutil.which("lscpu") is None:
        pytest.skip("no lscpu to cross-check the CPU fields")
    out = subprocess.run(["lscpu"], capture_output=True, text=True, env={"LC_ALL": "C"}).stdout
    fields = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in out.splitlines() if ":" in line)}
    if "Model name" in fields:
        assert info["cpu"] == fields["Model name"]
    if fields.get("CPU family", "").isdigit():
        assert info["cpu_family"] == int(fields["CPU family"]) and info["cpu_model"] == int(fields["Model"])


def test_machine_info_reports_the_threads_in_force_when_it_is_called():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert machine_info()["torch_threads"] == 1
    finally:
        torch.set_num_threads(before)
