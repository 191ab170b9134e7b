"""Builds the DACOOP-A network (REFERENCE.md, "Network") with seeded random weights -- our
own weights, not the authors' -- and exports it with torch's TorchScript exporter and
with its newer dynamo exporter, plus reference outputs computed by torch.

Usage: export_arch.py OUT_DIR

Writes arch_torchscript.onnx, arch_dynamo.onnx and arch_reference.json (observations,
Q-values and attention), the fixtures of tests/onnx_exports.rs.
"""
import json
import os
import sys

import torch
import torch.nn as nn


class Net(nn.Module):
    def __init__(self, actions=24):
        super().__init__()
        self.f_e = nn.Linear(2, 128)
        self.key = nn.Linear(128, 64)
        self.attention = nn.Linear(64 + 128 + 5, 1)
        self.hidden = nn.Linear(5 + 128, 128)
        self.adv1 = nn.Linear(128, 64)
        self.adv2 = nn.Linear(64, actions)
        self.val1 = nn.Linear(128, 64)
        self.val2 = nn.Linear(64, 1)

    def forward(self, obs):
        b = obs.shape[0]
        local = obs[:, :5]
        nb = obs[:, 5:].reshape(b, -1, 2)  # [B, K, 2]
        e = torch.relu(self.f_e(nb))  # [B, K, 128]
        mean = e.mean(dim=1, keepdim=True).expand_as(e)
        k = torch.relu(self.key(e))
        loc = local.unsqueeze(1).expand(-1, e.shape[1], -1)
        score = self.attention(torch.cat([k, mean, loc], dim=2)).squeeze(2)  # [B, K]
        alpha = torch.softmax(score, dim=1)
        weighted = (alpha.unsqueeze(2) * e).sum(dim=1)
        x = torch.relu(self.hidden(torch.cat([local, weighted], dim=1)))
        a = self.adv2(torch.relu(self.adv1(x)))
        v = self.val2(torch.relu(self.val1(x)))
        q = v + a - a.mean(dim=1, keepdim=True)
        return q, alpha


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(20261213)
    net = Net().eval()
    obs = torch.rand(16, 9) * 2 - 1
    with torch.no_grad():
        q, att = net(obs)
    batch = torch.export.Dim("batch", min=1, max=4096)
    torch.onnx.export(net, (obs,), os.path.join(out, "arch_torchscript.onnx"), input_names=["obs"],
                      output_names=["q", "attention"], dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"},
                                                                   "attention": {0: "batch"}},
                      opset_version=17, dynamo=False)
    torch.onnx.export(net, (obs,), os.path.join(out, "arch_dynamo.onnx"), input_names=["observation"],
                      output_names=["q_values", "scores"], dynamic_shapes={"obs": {0: batch}}, dynamo=True)
    # One self-contained file (the dynamo exporter writes weights beside it by default).
    import onnx
    path = os.path.join(out, "arch_dynamo.onnx")
    onnx.save(onnx.load(path), path, save_as_external_data=False)
    if os.path.exists(path + ".data"):
        os.remove(path + ".data")
    with open(os.path.join(out, "arch_reference.json"), "w") as f:
        json.dump({"cases": [{"observation": o.tolist(), "q": qq.tolist(), "attention": a.tolist()}
                             for o, qq, a in zip(obs, q, att)]}, f)


if __name__ == "__main__":
    main()
