"""A user's method registered through the ``vsplan.methods`` entry point (tests/test_methods.py).

IBVS with the interaction matrix at the desired features and a gain scaled by 1.5: a different controller
than any built-in, built from the same knowledge (``K_hat``, ``d*-hat``, the measured desired image).
"""

from vsplan.control import ClassicalIBVS
from vsplan.methods import ControllerInputs, MethodSpec, goal_depths


def _build(x: ControllerInputs) -> ClassicalIBVS:
    kn = x.knowledge
    Z = goal_depths(x.s_goal, kn.K_hat, kn.d_star_hat)
    return ClassicalIBVS(x.s_goal, Z, kn.K_hat, lam=1.5 * x.servo.gain, interaction="desired")


EXAMPLE_IBVS = MethodSpec("example_ibvs", _build, description="IBVS-desired at 1.5x the regulators' gain")
