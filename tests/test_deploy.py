import json

import numpy as np
import pytest
import torch

from cac.algos.config import to_dict
from cac.algos.presets import preset_config
from cac.cli import main
from cac.models.c3m import C3MController, C3MNetConfig, save_c3m
from cac.models.policy import GaussianPolicy, PolicyConfig, save_policy
from cac.systems import make_system

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


def _run(tmp_path, system_name, algo="ppo", seed=0, bound_mean=False):
    run = tmp_path / f"{system_name}-{algo}"
    run.mkdir()
    config = preset_config(algo, system_name, "smoke")
    (run / "config.json").write_text(json.dumps(to_dict(config)))
    system = make_system(system_name)
    torch.manual_seed(seed)
    if algo == "c3m":
        net = C3MController(C3MNetConfig(system_name, (32,), 8), system)
        save_c3m(run / "policy.pt", net)
    else:
        net = GaussianPolicy(PolicyConfig(system_name, bound_mean=bound_mean), system)
        with torch.no_grad():  # a policy far from δu = 0, so clipping and parity are exercised
            net.net[-1].weight.normal_(0, 1.0)
        save_policy(run / "policy.pt", net)
    return run, net, system


def _inputs(system, count, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = system.x_min + (system.x_max - system.x_min) * torch.rand(count, system.n, generator=g)
    x_ref = x + 0.2 * torch.randn(count, system.n, generator=g)
    u_ref = system.u_min + (system.u_max - system.u_min) * torch.rand(count, system.m, generator=g)
    u_ref[0], u_ref[1] = system.u_min, system.u_max  # a reference on U's bounds, too
    t = torch.rand(count, 1, generator=g)
    return x, x_ref, u_ref, t


@pytest.mark.parametrize(
    ("name", "algo", "bound_mean"),
    [
        ("car", "ppo", False),
        ("turtlebot", "cac", False),
        ("pvtol", "c3m", False),
        ("quadrotor", "ppo", True),
    ],
)
def test_onnx_graph_matches_the_torch_policy(tmp_path, capsys, name, algo, bound_mean):
    from cac.deploy import load

    run, net, system = _run(tmp_path, name, algo, bound_mean=bound_mean)
    out = tmp_path / f"{name}.onnx"
    assert main(["export", str(run), "--out", str(out), "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)
    out.unlink()  # the metadata left alone is replaced only with --force too
    assert main(["export", str(run), "--out", str(out)]) == 2
    assert f"{out}.json exists; choose another --out, or pass --force" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(out), "--force", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == meta
    assert meta["system"] == name and [s["name"] for s in meta["state"]] == list(
        system.spec.state_names
    )
    assert meta["dt"] == system.dt and meta["inputs"]["x"] == system.n
    x, x_ref, u_ref, t = _inputs(system, 64)
    with torch.no_grad():
        expected = torch.clamp(u_ref + net.mean(x, x_ref, u_ref, t), system.u_min, system.u_max)
    controller = load(out, system=name)
    batch = controller.control(x.numpy(), x_ref.numpy(), u_ref.numpy(), t.numpy())
    np.testing.assert_allclose(batch, expected.numpy(), atol=1e-5, rtol=0)
    one = controller.control(x[0].numpy(), x_ref[0].numpy(), u_ref[0].numpy(), float(t[0]))
    np.testing.assert_allclose(one, expected[0].numpy(), atol=1e-5, rtol=0)


def test_runtime_clamps_to_U_and_checks_its_inputs(tmp_path):
    from cac.deploy import load

    run, _, _ = _run(tmp_path, "car")
    out = tmp_path / "car.onnx"
    assert main(["export", str(run), "--out", str(out)]) == 0
    controller = load(out)
    x = np.array([0.0, 0.0, 0.0, 1.5])
    u = controller.control(x, x, [100.0, -100.0], 0.0)
    np.testing.assert_allclose(u, [3.0, -3.0])
    with pytest.raises(ValueError, match="x must have 4 entries per state"):
        controller.control(x[:3], x, [0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="batch size"):
        controller.control(np.zeros((2, 4)), np.zeros((3, 4)), np.zeros((2, 2)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="controls 'car', not 'pvtol'"):
        load(out, system="pvtol")


def test_runtime_refuses_non_finite_inputs(tmp_path):
    from cac.deploy import load

    run, _, _ = _run(tmp_path, "car")
    out = tmp_path / "car.onnx"
    assert main(["export", str(run), "--out", str(out)]) == 0
    controller = load(out)
    x, u_ref = np.array([0.0, 0.1, 0.0, 1.5]), np.array([0.0, 0.0])
    for bad in (float("nan"), float("inf"), -float("inf"), 1e39):  # 1e39 is inf as float32
        with pytest.raises(ValueError, match=r"^x is not finite: \[(nan|-?inf), 0\.1, 0, 1\.5\]"):
            controller.control(np.where([True, False, False, False], bad, x), x, u_ref, 0.0)
        with pytest.raises(ValueError, match=r"^x_ref is not finite"):
            controller.control(x, np.where([False, False, True, False], bad, x), u_ref, 0.0)
        with pytest.raises(ValueError, match=r"^u_ref is not finite"):
            controller.control(x, x, [0.0, bad], 0.0)
        with pytest.raises(ValueError, match=r"^t is not finite"):
            controller.control(x, x, u_ref, bad)
    batch = np.zeros((5, 4))
    batch[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"x is not finite: \[0, 0, nan, 0\] in state\(s\) \[3\]"):
        controller.control(batch, np.zeros((5, 4)), np.zeros((5, 2)), np.zeros(5))


def test_runtime_refuses_a_non_finite_output(tmp_path):
    from cac.deploy import load

    run, net, _ = _run(tmp_path, "car")
    with torch.no_grad():  # a corrupt model: every output is NaN whatever the input
        net.net[-1].weight.fill_(float("nan"))
    save_policy(run / "policy.pt", net)
    out = tmp_path / "corrupt.onnx"
    assert main(["export", str(run), "--out", str(out)]) == 0
    x = np.array([0.0, 0.0, 0.0, 1.5])
    with pytest.raises(RuntimeError, match="the controller's output is not finite"):
        load(out).control(x, x, [0.0, 0.0], 0.0)


def test_export_refuses_runs_without_a_policy(tmp_path, capsys):
    run = tmp_path / "lqr"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(to_dict(preset_config("lqr", "car", "smoke"))))
    assert main(["export", str(run), "--out", str(tmp_path / "x.onnx")]) == 2
    assert "has no policy network to export" in capsys.readouterr().err
    ppo = tmp_path / "ppo"
    ppo.mkdir()
    (ppo / "config.json").write_text(json.dumps(to_dict(preset_config("ppo", "car", "smoke"))))
    assert main(["export", str(ppo), "--out", str(tmp_path / "y.onnx")]) == 2
    assert "no policy to export" in capsys.readouterr().err
