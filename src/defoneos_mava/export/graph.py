"""The actor as an ONNX graph, built node by node from the checkpoint's arrays (no torch).

Inputs: ``obs`` [batch, obs_dim] float32 and ``agent_index`` [batch] int64 (the agent's slot,
0..15, as in training). Output: ``action`` [batch, 4] float32, the offboard setpoint in SI units.

    h0     = tanh(obs @ W_obs + W_slot[agent_index] + b0)     # the first layer, split (actor.py)
    h_k    = tanh(Gemm(h_{k-1}, W_k, b_k))
    mean   = Gemm(h_last, W_out, b_out)
    action = tanh(mean) * bounds
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .actor import ActorWeights, split_first_layer

OPSET = 17
IR_VERSION = 8  # what onnxruntime and most embedded runtimes load; opset 17 needs no newer


def _constant(name: str, array: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.ascontiguousarray(array), name)


def build_actor_model(weights: ActorWeights, bounds: tuple[float, ...], metadata: dict[str, str]) -> onnx.ModelProto:
    w0, b0 = weights.layers[0]
    w_slot, w_obs = split_first_layer(w0)
    initializers = [_constant("w_obs", w_obs), _constant("w_slot", w_slot), _constant("b0", b0), _constant("bounds", np.asarray(bounds, np.float32))]
    nodes = [
        helper.make_node("MatMul", ["obs", "w_obs"], ["l0_obs"]),
        helper.make_node("Gather", ["w_slot", "agent_index"], ["l0_slot"], axis=0),
        helper.make_node("Add", ["l0_obs", "l0_slot"], ["l0_sum"]),
        helper.make_node("Add", ["l0_sum", "b0"], ["l0_pre"]),
    ]
    x = "l0_pre"
    for i, (w, b) in enumerate(weights.layers[1:], start=1):
        nodes.append(helper.make_node("Tanh", [x], [f"h{i - 1}"]))
        initializers += [_constant(f"w{i}", w), _constant(f"b{i}", b)]
        x = f"l{i}_pre"
        nodes.append(helper.make_node("Gemm", [f"h{i - 1}", f"w{i}", f"b{i}"], [x]))
    nodes += [helper.make_node("Tanh", [x], ["squashed"]), helper.make_node("Mul", ["squashed", "bounds"], ["action"])]
    graph = helper.make_graph(
        nodes, "defoneos_mava_actor",
        inputs=[
            helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", weights.obs_dim]),
            helper.make_tensor_value_info("agent_index", TensorProto.INT64, ["batch"]),
        ],
        outputs=[helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 4])],
        initializer=initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="defoneos-mava", ir_version=IR_VERSION)
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    return model
