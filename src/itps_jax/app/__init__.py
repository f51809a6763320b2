"""A local web app for steering a policy by hand: ``python -m itps_jax.app --scene maze2d``
(or ``--scene block_stacking``: the pick policy, seen from above, in the shipped trials' layouts).

A person sets the agent's start, sees the policy's unconditional samples, then draws a sketch,
clicks a point or drags a correction and sees the steered batch for one method or all six side
by side. Needs the ``app`` extra (``pip install itps_jax[app]``: FastAPI and uvicorn); the page
is plain HTML, JavaScript and CSS shipped with the package.
"""

from itps_jax.app.engine import Steerer, SteerRequest
from itps_jax.app.scenes import SCENES, InputError, Rollout, SceneAdapter, Scored, load_scene
from itps_jax.app.server import create_app, parse_steer, resolve_trials_path
from itps_jax.app.worker import LatestWins, Superseded

__all__ = [
    "InputError",
    "LatestWins",
    "Rollout",
    "SCENES",
    "SceneAdapter",
    "Scored",
    "SteerRequest",
    "Steerer",
    "Superseded",
    "create_app",
    "load_scene",
    "parse_steer",
    "resolve_trials_path",
]
