"""``python -m itps_jax.app --scene NAME [--port N] [--host H] [--trials-dir DIR]``: NAME is a registered
scene (:func:`itps_jax.scenes.scene_names`)."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import ipaddress
import socket
import sys
from pathlib import Path

from itps_jax.scenes import scene_names

#: Where trials are saved when no ``--trials-dir`` is given.
DEFAULT_TRIALS_DIR = Path.home() / ".itps_jax" / "trials"


def main(argv=None) -> int:
    """Starts the app and serves until interrupted."""
    ap = argparse.ArgumentParser(prog="python -m itps_jax.app",
                                 description="Steer a policy by hand in the browser.")
    ap.add_argument("--scene", choices=scene_names(), default="maze2d")
    ap.add_argument("--policy", default=None,
                    help="a shipped policy name or pretrained_model folder (default: the scene's DP)")
    ap.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: localhost only)")
    ap.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    ap.add_argument("--trials-dir", type=Path, action="append", default=None,
                    help=f"folder trial files are read from and saved to; repeatable (default {DEFAULT_TRIALS_DIR})")
    ap.add_argument("--precompile", default="rs,ss",
                    help="methods compiled at startup, comma-separated, 'all' or 'none' (the rest compile on first use)")
    ap.add_argument("--batch-size", type=int, default=32, help="B of the precompiled programs and the page's default")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                    help="a diffusion policy's U-Net arithmetic (DiffusionPolicy.compute_dtype)")
    ap.add_argument("--unet-impl", default="reference",
                    help="a diffusion policy's U-Net implementation (DiffusionPolicy.unet_impl), e.g. gemm")
    args = ap.parse_args(argv)

    try:
        import uvicorn
    except ImportError:
        print("The app needs FastAPI and uvicorn: pip install 'itps_jax[app]'", file=sys.stderr)
        return 2
    # Take the port before loading the policy (seconds to minutes), so that a port in use fails
    # at once; and before printing the URL, so that a client that reads it can connect at once
    # (the backlog holds it until uvicorn accepts).
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((args.host, args.port))
        sock.listen(128)
    except OSError as e:
        sock.close()
        shown = f"[{args.host}]" if family == socket.AF_INET6 else args.host
        why = "the port is in use; pick another --port (0 picks a free one)" if e.errno == errno.EADDRINUSE else (
            e.strerror or str(e))
        print(f"error: cannot listen on {shown}:{args.port}: {why}", file=sys.stderr)
        return 2
    with sock:
        return _serve(ap, args, sock)


def _serve(ap, args, sock) -> int:
    """Loads the scene and its policy and serves the app on ``sock`` until interrupted."""
    import uvicorn

    import itps_jax
    from itps_jax.app.view import load_view
    from itps_jax.app.server import create_app
    from itps_jax.policies.unet import IMPLS

    print(f"loading the {args.scene} scene and its policy ...", flush=True)
    policy = itps_jax.load_pretrained(args.policy) if args.policy else None
    scene = load_view(args.scene, policy=policy)
    if (args.dtype, args.unet_impl) != ("float32", "reference"):
        if not isinstance(scene.policy, itps_jax.DiffusionPolicy):
            ap.error("--dtype and --unet-impl apply to a diffusion policy only")
        if args.unet_impl not in IMPLS:
            ap.error(f"--unet-impl must be one of {IMPLS}")
        scene.policy = dataclasses.replace(scene.policy, compute_dtype=args.dtype, unet_impl=args.unet_impl)
    precompile = [] if args.precompile == "none" else [m.strip() for m in args.precompile.split(",") if m.strip()]
    host, port = sock.getsockname()[:2]
    app = create_app(scene, args.trials_dir or [DEFAULT_TRIALS_DIR], precompile=precompile,
                     batch_size=args.batch_size, host=host, port=port)
    shown = f"[{host}]" if sock.family == socket.AF_INET6 else host
    print(f"trial folders: {', '.join(str(d) for d in app.state.trials_dirs)}", flush=True)
    if not ipaddress.ip_address(host).is_loopback:
        print(f"note: listening on {host}, so other machines on the network can reach the app", flush=True)
    print(f"itps_jax app ({args.scene}) at http://{shown}:{port}/", flush=True)
    uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=[sock])
    return 0


if __name__ == "__main__":
    sys.exit(main())
