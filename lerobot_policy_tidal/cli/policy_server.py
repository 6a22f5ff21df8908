"""LeRobot's async-inference policy server, serving third-party policy types (`tidal` among them).

    python -m lerobot_policy_tidal.cli.policy_server --host=127.0.0.1 --port=8080 --fps=50 \\
        --rename_map='{"observation.images.workspace": "observation.image"}'

The flags are those of `python -m lerobot.async_inference.policy_server` (host, port, fps, inference_latency,
obs_queue_timeout) plus `rename_map`. Robots connect with LeRobot's own client,
`python -m lerobot.async_inference.robot_client`; docs/async_inference.md has the full commands.

Everything is LeRobot's server (gRPC service, observation queue and filter, pre/post-processing, chunk
timing) except five adaptations, each a few lines below:

1. Plugin policy types are accepted. LeRobot's server imports no plugins and refuses any `policy_type`
   outside the fixed list `lerobot.async_inference.constants.SUPPORTED_POLICIES`, although the rest of its
   code (`get_policy_class`, `make_pre_post_processors`) resolves any registered type.
2. `rename_map` (robot key -> policy key, as lerobot-rollout's flag). LeRobot's client sends no rename map,
   and the server resizes each camera frame to the policy feature of the camera's own key before its
   preprocessor renames keys, so without this a checkpoint whose image key is not the robot's cannot be served.
3. `observation.state` is routed like lerobot-rollout routes it when the client's state does not fit the
   policy: LeRobot's client packs every float feature of the robot into the state, lerobot-rollout only the
   `*.pos` / `*.vel` ones; the latter is used when it gives the policy's state size.
4. A TIDAL policy continues its schedule across requests: each request is one micro cycle on the cached
   intent (`TidalPolicy.predict_action_chunk(..., continue_schedule=True)`), and the backbone runs only at
   macro boundaries. LeRobot's server calls `predict_action_chunk` once per request and never `reset()`;
   TIDAL's default `predict_action_chunk` is a full stateless inference.
5. An observation at or past the last action the server sent is run even when LeRobot's similarity filter
   would drop it: the client has then executed every action it got, so its queue is empty. LeRobot's client
   clears its `must_go` flag after the observation's send returns; when the chunk that answers it arrives
   first (a busy machine), the flag stays cleared, every later observation is sent as not `must_go`, and the
   filter (state distance < 1) drops them all: the robot would get no further actions.
"""

import logging
import pickle  # nosec: the same client data LeRobot's server unpickles
from concurrent import futures
from dataclasses import asdict, dataclass, field
from pprint import pformat

import draccus
import grpc
from lerobot.async_inference import constants
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.configs import PreTrainedConfig
from lerobot.transport import services_pb2, services_pb2_grpc  # type: ignore
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_policy_tidal.modeling_tidal import TidalPolicy


@dataclass
class PluginPolicyServerConfig(PolicyServerConfig):
    # Robot observation key -> policy input key, e.g. {"observation.images.workspace": "observation.image"}.
    rename_map: dict[str, str] = field(default_factory=dict)


def accept_plugin_policies() -> list[str]:
    """Import the installed plugins and add their policy types to LeRobot's supported list; returns those added."""
    register_third_party_plugins()
    plugin_types = [
        name for name, cls in PreTrainedConfig.get_known_choices().items()
        if not cls.__module__.startswith("lerobot.")
    ]
    # policy_server.py imported this very list object (`from .constants import SUPPORTED_POLICIES`): extend it in place.
    added = [name for name in plugin_types if name not in constants.SUPPORTED_POLICIES]
    constants.SUPPORTED_POLICIES.extend(added)
    return added


class PluginPolicyServer(PolicyServer):
    """LeRobot's PolicyServer with adaptations 2-5 of the module docstring."""

    def __init__(self, config: PluginPolicyServerConfig):
        super().__init__(config)
        self.rename_map: dict[str, str] = {}
        self.last_sent_timestep: int | None = None  # of the last action of the last chunk sent

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        specs = pickle.loads(request.data)  # nosec
        if isinstance(specs, RemotePolicyConfig) and not specs.rename_map and self.config.rename_map:
            specs.rename_map = dict(self.config.rename_map)
            request = services_pb2.PolicySetup(data=pickle.dumps(specs))
        reply = super().SendPolicyInstructions(request, context)
        if self.policy is not None:
            self.rename_map = dict(specs.rename_map)
            self.last_sent_timestep = None
            self._route_state_like_rollout()
        return reply

    @property
    def policy_image_features(self):
        # Looked up by the robot's observation keys, before the preprocessor renames them.
        features = self.policy.config.image_features
        renamed = {robot: features[policy] for robot, policy in self.rename_map.items() if policy in features}
        return {**features, **renamed}

    def _route_state_like_rollout(self) -> None:
        state, wanted = self.lerobot_features.get(OBS_STATE), self.policy.config.robot_state_feature
        if state is None or wanted is None or tuple(state["shape"]) == tuple(wanted.shape):
            return
        names = [name for name in state["names"] if name.endswith((".pos", ".vel"))]
        if (len(names),) == tuple(wanted.shape):
            self.lerobot_features[OBS_STATE] = {**state, "shape": (len(names),), "names": names}
            self.logger.info(f"observation.state: the robot's *.pos/*.vel features {names}, as lerobot-rollout")

    def _obs_sanity_checks(self, obs, previous_obs) -> bool:
        if self.last_sent_timestep is not None and obs.get_timestep() >= self.last_sent_timestep:
            with self._predicted_timesteps_lock:
                return obs.get_timestep() not in self._predicted_timesteps
        return super()._obs_sanity_checks(obs, previous_obs)

    def _predict_action_chunk(self, observation_t):
        chunk = super()._predict_action_chunk(observation_t)
        if chunk:
            self.last_sent_timestep = chunk[-1].get_timestep()
        return chunk

    def _get_action_chunk(self, observation):
        if not isinstance(self.policy, TidalPolicy):
            return super()._get_action_chunk(observation)
        chunk = self.policy.predict_action_chunk(observation, continue_schedule=True)  # (B, H, A)
        counts = self.policy.call_counts
        self.logger.info(f"tidal schedule: {counts.chunks} chunks, {counts.backbone_calls} backbone calls, "
                         f"{counts.steps} control steps")
        return chunk[:, : self.actions_per_chunk, :]


@draccus.wrap()
def serve(cfg: PluginPolicyServerConfig) -> None:
    """lerobot.async_inference.policy_server.serve, with PluginPolicyServer."""
    added = accept_plugin_policies()
    logging.info(pformat(asdict(cfg)))
    policy_server = PluginPolicyServer(cfg)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    if server.add_insecure_port(f"{cfg.host}:{cfg.port}") == 0:
        raise OSError(f"cannot bind {cfg.host}:{cfg.port}")
    policy_server.logger.info(f"PolicyServer started on {cfg.host}:{cfg.port} (plugin policy types: {added})")
    server.start()
    server.wait_for_termination()


if __name__ == "__main__":
    serve()
