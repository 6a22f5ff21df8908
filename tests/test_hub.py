"""Hub push and pull of a TIDAL checkpoint against a real local HTTP Hub stand-in (HF_ENDPOINT=127.0.0.1).

`lerobot-train --policy.push_to_hub=true` runs unmodified as a subprocess: the TIDAL model card is validated
against HF_ENDPOINT (lerobot_policy_tidal/hub.py), which the stand-in serves, so nothing is stubbed.
"""

import json
import os
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request

import pytest
import torch
from helpers import MockHub
from helpers.cli import BIN

REPO_ID = "alice/tidal-intercept"
DATASET_ID = "local/intercept_shaped"
PUSHED = {
    "config.json",
    "model.safetensors",
    "train_config.json",
    "README.md",
    "policy_preprocessor.json",
    "policy_preprocessor_step_3_normalizer_processor.safetensors",
    "policy_postprocessor.json",
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
}


def run(cmd: list[str], env: dict, timeout: float = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(
            f"{cmd[:2]} exited {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}"
            f"\n--- stderr\n{proc.stderr[-8000:]}"
        )
    return proc


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    with MockHub(tmp_path_factory.mktemp("hub")) as server:
        yield server


@pytest.fixture
def hub_env(hub, tmp_path):
    # A fresh HF_HOME per test: downloads must come from the server, not from an earlier test's cache.
    return {**os.environ, **hub.env(), "HF_HOME": str(tmp_path / "hf_home")}


def test_stand_in_serves_what_huggingface_hub_uploads_and_downloads(hub, hub_env, tmp_path):
    folder = tmp_path / "folder"
    (folder / "sub").mkdir(parents=True)
    (folder / "config.json").write_text('{"a": 1}')
    (folder / "sub" / "w.safetensors").write_bytes(bytes(range(256)) * 40)
    (folder / "skip.log").write_text("not uploaded")
    script = textwrap.dedent(f"""
        import json, pathlib
        from huggingface_hub import HfApi, hf_hub_download, snapshot_download
        from huggingface_hub.errors import RemoteEntryNotFoundError, RepositoryNotFoundError
        api, out = HfApi(), {{}}
        api.create_repo("bob/files", exist_ok=True)
        api.create_repo("bob/files", exist_ok=True)  # exists: 409, accepted
        kw = dict(repo_id="bob/files", folder_path="{folder}", allow_patterns=["*.json", "*.safetensors"])
        out["first"] = api.upload_folder(commit_message="first", **kw).oid
        out["second"] = api.upload_folder(commit_message="unchanged", **kw).oid  # skipped: same oids
        out["files"] = sorted(api.list_repo_files("bob/files"))
        out["sha"] = api.repo_info("bob/files").sha
        out["w"] = pathlib.Path(hf_hub_download("bob/files", "sub/w.safetensors")).read_bytes().hex()
        snap = pathlib.Path(snapshot_download("bob/files"))
        out["snapshot"] = sorted(str(p.relative_to(snap)) for p in snap.rglob("*") if p.is_file())
        for name, repo, fname in (("missing_file", "bob/files", "nope.json"),
                                  ("missing_repo", "bob/nope", "config.json")):
            try:
                hf_hub_download(repo, fname)
            except (RemoteEntryNotFoundError, RepositoryNotFoundError) as err:
                out[name] = type(err).__name__
        print(json.dumps(out))
    """)
    proc = run([sys.executable, "-c", script], hub_env, timeout=120)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["first"] == out["second"] == out["sha"]
    assert out["files"] == out["snapshot"] == ["config.json", "sub/w.safetensors"]
    assert bytes.fromhex(out["w"]) == (folder / "sub" / "w.safetensors").read_bytes()
    assert (
        out["missing_file"] == "RemoteEntryNotFoundError" and out["missing_repo"] == "RepositoryNotFoundError"
    )
    assert hub.commits("bob/files") == ["first"]


def test_stand_in_rejects_a_card_without_valid_yaml_metadata(hub):
    def post(content: str) -> int:
        req = urllib.request.Request(
            f"{hub.url}/api/validate-yaml",
            method="POST",
            data=json.dumps({"repoType": "model", "content": content}).encode(),
            headers={"Content-Type": "application/json"},
        )
        try:
            with urllib.request.urlopen(req, timeout=10) as resp:
                return resp.status
        except urllib.error.HTTPError as err:
            return err.code

    assert post("---\nlicense: apache-2.0\n---\n# card") == 200
    assert post("---\nlicense: [apache\n---\n# card") == 400
    assert post("# no metadata") == 400


@pytest.fixture(scope="module")
def intercept_shaped_dataset(tmp_path_factory):
    """Random frames with the `intercept` env's shapes (32 px camera, 7-d state, 4-d action): a policy trained
    on it can be evaluated on that env. 2 episodes x 40 frames; nothing here needs the env's data
    collector."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.images.workspace": {
            "dtype": "image",
            "shape": (32, 32, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    root = tmp_path_factory.mktemp("data") / "intercept_shaped"
    ds = LeRobotDataset.create(DATASET_ID, fps=50, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(40):
            ds.add_frame(
                {
                    "observation.images.workspace": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                    "observation.state": rng.normal(size=7).astype(np.float32),
                    "action": rng.normal(size=4).astype(np.float32),
                    "task": "put the cube in the drawer",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def pushed(hub, intercept_shaped_dataset, tmp_path_factory):
    """`lerobot-train ... --policy.push_to_hub=true --policy.repo_id=alice/...` against the stand-in."""
    from lerobot.common import train_utils

    import lerobot_policy_tidal  # noqa: F401  (routes TIDAL's card through LeRobot's generate_model_card)

    assert getattr(train_utils.generate_model_card, "_tidal_hook", False), (
        "the plugin must route lerobot.common.train_utils.generate_model_card to lerobot_policy_tidal.hub "
        "for "
        "a "
        "TIDAL config; lerobot's default card is validated against a hard-coded https://huggingface.co"
    )
    tmp = tmp_path_factory.mktemp("push")
    env = {**os.environ, **hub.env(), "HF_HOME": str(tmp / "hf_home")}
    proc = run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=tidal",
            f"--dataset.repo_id={DATASET_ID}",
            f"--dataset.root={intercept_shaped_dataset}",
            "--steps=2",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
            "--policy.device=cpu",
            "--trackio.enable=false",
            "--policy.push_to_hub=true",
            f"--policy.repo_id={REPO_ID}",
            f"--output_dir={tmp / 'out'}",
        ],
        env,
    )
    return proc.stdout + proc.stderr, tmp / "out" / "checkpoints" / "last" / "pretrained_model"


def _weights(data: bytes) -> tuple[dict, dict]:
    """A safetensors file's metadata and each tensor's bytes."""
    from safetensors.torch import load

    header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])
    tensors = {name: t.numpy().tobytes() for name, t in load(data).items()}
    return header.get("__metadata__", {}), tensors


def test_push_uploads_config_weights_processors_and_model_card(hub, pushed):
    log, checkpoint = pushed
    assert f"Model pushed to {hub.url}/{REPO_ID}" in log
    files = hub.files(REPO_ID)
    assert set(files) == PUSHED
    # LeRobot 0.7's publish_trained_model: the policy, the preprocessor, the postprocessor, then card and
    # train config
    assert hub.commits(REPO_ID) == [
        "Upload policy",
        "Upload DataProcessorPipeline",
        "Upload DataProcessorPipeline",
        "Upload model card and train config",
    ]
    # The same tensors and metadata (safetensors writes its metadata map in no fixed order, so the header's
    # bytes may differ between two saves of one model).
    assert _weights(files["model.safetensors"]) == _weights((checkpoint / "model.safetensors").read_bytes())
    assert json.loads(files["config.json"]) == json.loads((checkpoint / "config.json").read_text())
    for name in PUSHED - {"README.md", "train_config.json", "model.safetensors"}:
        assert files[name] == (checkpoint / name).read_bytes(), name

    card = files["README.md"].decode()
    meta = card.split("---")[1]
    assert (
        "model_name: tidal" in meta and f"datasets: {DATASET_ID}" in meta and "library_name: lerobot" in meta
    )
    assert f"# TIDAL policy: `{REPO_ID}`" in card
    assert "| Inference schedule | `tidal` |" in card
    assert "| H: actions per chunk (`chunk_size`) | 16 |" in card
    assert "| N: actions executed per micro step (`n_action_steps`) | 4 |" in card
    assert "| K: micro steps under one intent in training (`latency_stages`) | 4 |" in card
    assert f"- **Repository:** `{DATASET_ID}`" in card and "2 / 80 at 50 FPS" in card
    assert ("POST", "/api/validate-yaml") in hub.requests


def test_load_from_the_hub_gives_bit_identical_actions_to_the_local_checkpoint(
    hub, hub_env, pushed, tmp_path
):
    _, checkpoint = pushed
    result = tmp_path / "actions.pt"
    script = textwrap.dedent(f"""
        import sys
        import torch
        from safetensors.torch import load_file
        import lerobot_policy_tidal  # registers `tidal`, as lerobot's plugin discovery would
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot_policy_tidal import TidalPolicy

        sys.path.insert(0, "{os.path.dirname(os.path.abspath(__file__))}")
        from helpers.weights import perturb_weights

        torch.manual_seed(0)
        raw = [{{"observation.images.workspace": torch.rand(3, 32, 32), "observation.state": torch.randn(7),
                 "task": "put the cube in the drawer"}} for _ in range(24)]
        saved = load_file("{checkpoint}/model.safetensors")
        runs, same_weights = {{}}, {{}}
        for name, source in (("local", "{checkpoint}"), ("hub", "{REPO_ID}"), ("perturbed", "{REPO_ID}")):
            policy = TidalPolicy.from_pretrained(source)
            state = policy.state_dict()
            same_weights[name] = sorted(state) == sorted(saved) and all(torch.equal(state[k], saved[k])
                                                                        for k in saved)
            if name == "perturbed":
                # 2 training steps leave the head near zero: other weights must act otherwise
                perturb_weights(policy, seed=0)
            pre, post = make_pre_post_processors(policy.config, pretrained_path=source)
            policy.reset()
            torch.manual_seed(1)
            runs[name] = torch.stack([post(policy.select_action(pre(obs))) for obs in raw])
        torch.save((runs, same_weights), "{result}")
    """)
    run([sys.executable, "-c", script], hub_env, timeout=300)
    runs, same_weights = torch.load(result)
    assert same_weights == {
        "local": True,
        "hub": True,
        "perturbed": True,
    }  # loaded: the pushed weights, exactly
    assert runs["hub"].shape == (24, 1, 4)
    assert torch.equal(runs["local"], runs["hub"])
    assert (
        runs["perturbed"] - runs["hub"]
    ).abs().max() > 0.05  # the same noise, other weights: other actions
    downloaded = {
        path.rsplit("/", 1)[-1]
        for method, path in hub.requests
        if method == "GET" and path.startswith(f"/{REPO_ID}/resolve/")
    }
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
    } <= downloaded


def test_lerobot_eval_runs_the_policy_by_repo_id_on_the_intercept_env(hub, hub_env, pushed, tmp_path):
    out = tmp_path / "eval"
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={REPO_ID}",
            "--policy.device=cpu",
            "--env.type=intercept",
            "--env.task=static",
            "--env.image_size=32",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={out}",
        ],
        hub_env,
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    fetched = [
        path for method, path in hub.requests if method == "GET" and path.startswith(f"/{REPO_ID}/resolve/")
    ]
    assert f"/{REPO_ID}/resolve/main/config.json" in fetched
