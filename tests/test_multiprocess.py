"""Multi-process training: `accelerate launch` runs 2 DDP processes (gloo on CPU) of `lerobot-train`.

accelerate 1.16 starts several CPU processes only through its torchrun path (`--multi_gpu`); lerobot then
builds `Accelerator(cpu=True)` from `--policy.device=cpu`, which makes it DDP over gloo.
"""

import contextlib
import socket
import subprocess
import warnings

from helpers.cli import BIN

from lerobot_policy_tidal import TidalPolicy

ATTEMPT_TIMEOUT_S = 180  # a run takes 12-25 s here; see `launch` for what a timeout means


def free_port() -> int:
    with socket.socket() as s:  # a fixed 29500 would collide with any other DDP run on this machine
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(cmd: list[str], timeout: float) -> tuple[int | None, str]:
    """(exit code, output); on timeout (None, output) after killing the launcher and every rank it started.

    torchrun starts each rank in a session of its own, so killing the launcher's process group is not enough.
    """
    import psutil

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, out
    except subprocess.TimeoutExpired:
        family = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
        for p in family:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()
        psutil.wait_procs(family, timeout=30)
        out, _ = proc.communicate()
        return None, out


def test_two_process_training_exits_0_and_writes_a_loadable_checkpoint(synthetic_dataset, tmp_path):
    for attempt in (1, 2):
        out = tmp_path / f"out{attempt}"
        cmd = [
            str(BIN / "accelerate"),
            "launch",
            "--multi_gpu",
            "--num_processes",
            "2",
            "--num_machines",
            "1",
            "--mixed_precision",
            "no",
            "--dynamo_backend",
            "no",
            "--main_process_port",
            str(free_port()),
            str(BIN / "lerobot-train"),
            "--policy.type=tidal",
            "--dataset.repo_id=local/synthetic",
            f"--dataset.root={synthetic_dataset}",
            "--steps=4",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
            "--policy.push_to_hub=false",
            "--trackio.enable=false",
            "--policy.device=cpu",
            f"--output_dir={out}",
        ]
        rc, log = launch(cmd, ATTEMPT_TIMEOUT_S)
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        if (
            rc is None
            and attempt == 1
            and "End of training" in log
            and (ckpt / "model.safetensors").is_file()
        ):
            # Seen once in ~15 runs on a loaded machine: training and the checkpoint are complete, then a rank
            # hangs forever in teardown, when train() returns and frees the DDP model: c10d::Reducer's
            # destructor (called with the GIL held) joins ProcessGroupGloo's worker threads while one of them
            # waits for the GIL to release a tensor (torch 2.11; pytorch/pytorch#56297). Retried once, loudly.
            warnings.warn("2-process run hung in torch's gloo teardown after finishing; retrying once")
            continue
        break
    assert rc == 0, f"exit {rc} (None: killed after {ATTEMPT_TIMEOUT_S} s)\n{log[-8000:]}"
    # lerobot logs the data-parallel world size: 2 ranks in one process group (MULTI_CPU; gloo, as this torch
    # build has no MPI), and the model is DDP-wrapped by accelerator.prepare (replicated, not sharded).
    assert "Effective batch size: 4 x 2 dp workers x 1 grad accum = 8" in log
    assert "dp_replicate=2, dp_shard=1" in log
    assert "step:4 smpl:32" in log  # 4 optimizer steps of 2 x 4 samples
    assert (out / "checkpoints" / "000004" / "training_state" / "training_step.json").is_file()
    policy = TidalPolicy.from_pretrained(ckpt)
    assert policy.config.type == "tidal" and not policy.training
