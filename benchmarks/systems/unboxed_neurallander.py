"""The NeuralLander with boxes its references never reach: U's half-widths × 3, velocities ±2 m/s.

On the nominal task 41% of the test references' steps run at the state bound v_x = 1 m/s, a_z's
reference sits at its clip 0.75·U on every step, and a true-model oracle tracks no better than
the trained methods (``results/tracking_floor.md``): the task cannot tell whether contraction
guidance helps. Widening U's half-widths × 3 about their centres and the velocity bounds of X
to ±2 m/s (the positions keep theirs, whose bounds end an episode) is the smallest of the
widenings tried (× 3 or × 10 on U, × 1 or × 2 on the velocities) that leaves no reference step
on a velocity bound nor at the reference clip of U; the references follow from the same rule on
the wider boxes. The same oracle (k_p, k_d = 25, 10) then scores 1.08 on this system's
validation bank against 1.73 on the nominal one. Used as

    PYTHONPATH=benchmarks/systems cac sweep --systems unboxed_neurallander:NeuralLanderUnboxed ...

with ``--set total_steps=3000000``, the NeuralLander's ``quick`` budget (a system of one's own
gets the Car's).
"""

from __future__ import annotations

import dataclasses

from cac.systems.neural_lander import NEURAL_LANDER_SPEC, NeuralLander


class NeuralLanderUnboxed(NeuralLander):
    """The NeuralLander's f and B under U = [−3, −3, −15] … [3, 3, 21] and |v| ≤ 2 m/s."""

    SPEC = dataclasses.replace(
        NEURAL_LANDER_SPEC,
        name="neurallanderunboxed",
        x_bounds=((-5.0, -5.0, 0.0, -2.0, -2.0, -2.0), (5.0, 5.0, 2.0, 2.0, 2.0, 2.0)),
        u_bounds=((-3.0, -3.0, -15.0), (3.0, 3.0, 21.0)),
    )
