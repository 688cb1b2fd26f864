"""A scripted safeguard servicer for the robot client's tests (next to `stack_helpers`)."""

import threading

import numpy as np

from rewind.api.v1 import safeguard_service_pb2 as sg
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from services.common.tensors import decode_tensor, encode_tensor

EPOCH = 7
JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")


class ScriptedSafeguard(sg_grpc.SafeguardServiceServicer):
    """ACT back the measured pose every step, a short RESPAWN at step 2; records every request."""

    def __init__(self):
        self.lock = threading.Lock()
        self.opened: list[sg.OpenSessionRequest] = []
        self.steps: list[sg.StepRequest] = []
        self.closed: list[str] = []
        self.metadata: list[dict] = []

    def OpenSession(self, request, context):
        with self.lock:
            self.opened.append(request)
            self.metadata.append(dict(context.invocation_metadata()))
        resp = sg.OpenSessionResponse(session_id="s-1", policy_digest="abc", session_epoch=EPOCH)
        resp.checkpoint_db.name, resp.checkpoint_db.version = "cube", "f" * 64
        # A bimanual policy on every reading of both arms (21 per arm), as the sim's handover task.
        names = [
            f"{arm}_{j}.{q}" for arm in ("left", "right") for q in ("pos", "vel", "effort") for j in JOINTS
        ]
        actions = [f"{arm}_{j}.pos" for arm in ("left", "right") for j in JOINTS]
        resp.policy.policy_id, resp.policy.digest = "scripted", "abc"
        resp.policy.action_names.extend(actions)
        resp.policy.action_dim, resp.policy.chunk_size, resp.policy.feature_dim = 14, 4, 8
        resp.policy.control_hz = 30.0
        resp.policy.observation_spec.state_size = len(names)
        resp.policy.observation_spec.state_names.extend(names)
        resp.policy.observation_spec.position_indices.extend([*range(7), *range(21, 28)])
        return resp

    def Step(self, request, context):
        with self.lock:
            self.steps.append(request)
        state = decode_tensor(request.observation.state, dtype=np.float32, shape=(None,))
        n_arms = state.shape[0] // 21
        pose = np.concatenate([state[21 * i : 21 * i + 7] for i in range(n_arms)]).astype(np.float32)
        d = types_pb2.Decision(step_index=request.observation.step_index, session_epoch=EPOCH)
        if request.observation.step_index == 2:
            d.kind = types_pb2.DECISION_KIND_RESPAWN
            encode_tensor(np.stack([pose, pose]), out=d.respawn.trajectory)
            d.respawn.reason = "scripted"
        else:
            d.kind = types_pb2.DECISION_KIND_ACT
            encode_tensor(pose, out=d.action)
        return sg.StepResponse(decision=d)

    def CloseSession(self, request, context):
        with self.lock:
            self.closed.append(request.session_id)
        return sg.CloseSessionResponse()
