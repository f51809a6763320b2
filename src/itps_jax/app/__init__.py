"""A local web app for steering a policy by hand: ``python -m itps_jax.app --scene maze2d``
(or any registered scene, e.g. ``--scene block_stacking``: the pick policy, seen from above, in
the shipped trials' layouts; scenes are found through :mod:`itps_jax.scenes`).

A person sets the agent's start, sees the policy's unconditional samples, then draws a sketch,
clicks a point or drags a correction and sees the steered batch for one method or all six side
by side. Needs the ``app`` extra (``pip install itps_jax[app]``: FastAPI and uvicorn); the page
is plain HTML, JavaScript and CSS shipped with the package.
"""

from itps_jax.app.engine import Steerer, SteerRequest
from itps_jax.app.view import InputError, Rollout, Scored, View, load_view
from itps_jax.app.server import create_app, parse_steer, resolve_trials_path
from itps_jax.app.worker import LatestWins, Superseded

__all__ = [
    "InputError",
    "LatestWins",
    "Rollout",
    "Scored",
    "SteerRequest",
    "Steerer",
    "Superseded",
    "View",
    "create_app",
    "load_view",
    "parse_steer",
    "resolve_trials_path",
]
