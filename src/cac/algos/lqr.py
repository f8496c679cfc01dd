"""LQR and SD-LQR on the learned model (SPEC §9): controllers fitted once, no rollouts."""

from __future__ import annotations

from collections.abc import Callable

from cac.algos.base import FittedAlgorithm, check_trained_for
from cac.algos.config import TrainConfig
from cac.algos.fit_dynamics import FitResult, load_dynamics
from cac.control.lqr import LQRController
from cac.control.sdlqr import SDLQRController, fit_sdc, load_sdc, save_sdc
from cac.eval.controllers import Controller
from cac.models.dynamics import LearnedSystem
from cac.rundir import RunPaths


def load_run_model(run: RunPaths, config: TrainConfig) -> LearnedSystem:
    """The run's learned model, checked against the system its config names."""
    model = load_dynamics(run.dynamics)
    check_trained_for(run.dynamics, model.name, config)
    return model


class LQRAlgorithm(FittedAlgorithm):
    """δu = −K e with K from the CARE of the learned model linearised at the reference."""

    fits_dynamics = True
    config_sections = ("lqr", "cac.dynamics")

    def fit(self, run: RunPaths, fit: FitResult | None, log: Callable[[str], None]) -> None:
        """Nothing beyond the model: the gains are solved while the controller runs."""

    @classmethod
    def load_controller(cls, run: RunPaths, config: TrainConfig) -> Controller:
        return LQRController(load_run_model(run, config), config.lqr)


class SDLQRAlgorithm(FittedAlgorithm):
    """LQR on a learned state-dependent factorisation f̂(x) − f̂(x*) ≈ A_f(x, x*) e."""

    fits_dynamics = True
    config_sections = ("lqr", "sd_lqr", "cac.dynamics")

    def fit(self, run: RunPaths, fit: FitResult | None, log: Callable[[str], None]) -> None:
        if fit is None:
            raise RuntimeError("SD-LQR needs the dynamics fit's training states")
        c = self.config.sd_lqr
        sdc, metrics = fit_sdc(
            self.model(), fit.train_states, c.hidden, c.steps, c.batch, c.lr, self.config.seed
        )
        save_sdc(run.sdc, sdc, metrics)
        log(f"SD-LQR factorisation: held-out relative error {metrics}")

    @classmethod
    def load_controller(cls, run: RunPaths, config: TrainConfig) -> Controller:
        return SDLQRController(load_run_model(run, config), load_sdc(run.sdc), config.sd_lqr)
