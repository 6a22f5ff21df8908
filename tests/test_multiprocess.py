"""Multi-process training: `accelerate launch` runs 2 DDP processes (gloo on CPU) of `lerobot-train`.

accelerate 1.16 starts several CPU processes only through its torchrun path (`--multi_gpu`); lerobot then
builds `Accelerator(cpu=True)` from `--policy.device=cpu`, which makes it DDP over gloo.
"""

import socket
import subprocess

from conftest import BIN
from lerobot_policy_tidal import TidalPolicy


def free_port() -> int:
    with socket.socket() as s:  # a fixed 29500 would collide with any other DDP run on this machine
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_training_exits_0_and_writes_a_loadable_checkpoint(synthetic_dataset, tmp_path):
    out = tmp_path / "out"
    cmd = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
           "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port()),
           str(BIN / "lerobot-train"), "--policy.type=tidal", "--dataset.repo_id=local/synthetic",
           f"--dataset.root={synthetic_dataset}", "--steps=4", "--batch_size=4", "--num_workers=0",
           "--log_freq=1", "--policy.push_to_hub=false", "--wandb.enable=false", "--policy.device=cpu",
           f"--output_dir={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-8000:]
    # lerobot logs accelerator.num_processes: 2 ranks in one process group (MULTI_CPU; gloo, as this torch
    # build has no MPI), and the model is DDP-wrapped by accelerator.prepare.
    assert "Effective batch size: 4 x 2 = 8" in log
    assert "step:4 smpl:32" in log  # 4 optimizer steps of 2 x 4 samples
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (out / "checkpoints" / "000004" / "training_state" / "training_step.json").is_file()
    policy = TidalPolicy.from_pretrained(ckpt)
    assert policy.config.type == "tidal" and not policy.training
