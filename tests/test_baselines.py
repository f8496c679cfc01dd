import pandas as pd
import pytest
import torch

from cac.algos.loop import Trainer
from cac.algos.presets import preset_config
from cac.certificates.ccm import closed_loop, feedback_jacobian
from cac.control.sdlqr import SDLQRController, fit_sdc, load_sdc, save_sdc
from cac.models.c3m import C3MController, C3MNetConfig, load_c3m, save_c3m
from cac.sim.references import uniform
from cac.sim.tracking import Observation
from cac.systems import make_system


@pytest.mark.parametrize("name", ["car", "neurallander"])
def test_sdc_factorisation_satisfies_its_identity_on_held_out_states(name):
    system = make_system(name)
    states = uniform(system.x_min, system.x_max, 20_000, torch.Generator().manual_seed(0))
    _, metrics = fit_sdc(system, states, (64, 64), steps=800, batch=512, lr=3e-3, seed=0)
    # Held out: pairs drawn like the training pairs from another seed.
    assert metrics["heldout_rel_error"] < 0.1


def test_sd_lqr_at_zero_error_applies_no_correction(tmp_path):
    car = make_system("car")
    states = uniform(car.x_min, car.x_max, 2000, torch.Generator().manual_seed(0))
    sdc, metrics = fit_sdc(car, states, (16,), steps=5, batch=64)
    save_sdc(tmp_path / "sdc.pt", sdc, metrics)
    loaded = load_sdc(tmp_path / "sdc.pt")
    x = states[:4]
    controller = SDLQRController(car, loaded)
    du = controller(Observation(x, x, torch.zeros(4, 2), torch.zeros(4, 1)))
    torch.testing.assert_close(du, torch.zeros(4, 2))
    torch.save({"kind": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a cac SD-LQR factorisation"):
        load_sdc(tmp_path / "bad.pt")


def test_c3m_controller_structure_and_checkpoint(tmp_path):
    car = make_system("car")
    torch.manual_seed(0)
    controller = C3MController(C3MNetConfig("car", (32,), 8), car)
    x = uniform(car.x_min, car.x_max, 6, torch.Generator().manual_seed(1))
    zeros = torch.zeros(6, 2), torch.zeros(6, 1)
    # δu = w₂ tanh(w₁ e) vanishes at e = 0, whatever the weights.
    torch.testing.assert_close(controller.mean(x, x, *zeros), torch.zeros(6, 2))
    K = feedback_jacobian(controller.mean, x, x, *zeros)
    assert K.shape == (6, 2, 4) and K.abs().sum() > 0
    save_c3m(tmp_path / "c.pt", controller)
    loaded = load_c3m(tmp_path / "c.pt")
    x_ref = x + 0.1
    torch.testing.assert_close(loaded.mean(x, x_ref, *zeros), controller.mean(x, x_ref, *zeros))
    with pytest.raises(ValueError, match="not a cac C3M"):
        torch.save({"kind": "x"}, tmp_path / "bad.pt")
        load_c3m(tmp_path / "bad.pt")


def test_c3m_gradients_reach_the_controller_through_C_M():
    car = make_system("car")
    controller = C3MController(C3MNetConfig("car", (32,), 8), car)
    x = uniform(car.x_min, car.x_max, 8, torch.Generator().manual_seed(2))
    loop = closed_loop(car, x, x + 0.2, torch.zeros(8, 2), controller.mean, torch.zeros(8, 1))
    grads = torch.autograd.grad(loop.K.square().sum(), list(controller.parameters()))
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_c3m_loss_decreases_on_the_car(tmp_path):
    config = preset_config(
        "c3m", "car", "smoke", total_steps=4000, **{"c3m.grad_steps": 20, "c3m.batch": 256}
    )
    Trainer(config, tmp_path / "c3m", progress=False, log=lambda m: None).train()
    losses = pd.read_csv(tmp_path / "c3m" / "metrics.csv")["c3m_loss"]
    assert len(losses) >= 8
    assert losses.iloc[-3:].mean() < losses.iloc[:3].mean()
