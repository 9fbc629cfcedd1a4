"""``sb3-cbear enjoy``: run a saved model in its env, episode by episode, optionally recording videos (rl-zoo's enjoy.py)."""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from typing import Any

from sb3_cbear.cli.arguments import (
    ALGO_NAMES,
    AUTO,
    MODEL_MISMATCH_HELP,
    CLIError,
    Command,
    check_device,
    device_arg,
    first_message_line,
    positive_int,
    seed_arg,
)
from sb3_cbear.cli.files import refuse_own_input
from sb3_cbear.cli.models import check_model_file, detect_algo, load_cli_model, model_env_mismatch, recorded_env


def _enjoy_env(env_id: str, video_dir: str | None, max_episode_steps: int | None, prefix: str) -> Any:
    """The env of ``enjoy``: rendering ``rgb_array`` frames into ``video_dir`` through RecordVideo when asked.

    :raises CLIError: --record-video without moviepy, or an env that cannot render here (naming what to install or set)
    """
    import gymnasium as gym

    kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if video_dir is None:
        return gym.make(env_id, **kwargs)
    if importlib.util.find_spec("moviepy") is None:
        raise CLIError("--record-video needs moviepy, which is not installed (pip install 'sb3-cbear[video]')")
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    try:
        env.reset(seed=0)
        frame = env.render()
    except gym.error.DependencyNotInstalled as e:
        env.close()
        raise CLIError(f"--record-video: {env_id} cannot render: {first_message_line(e)} (pip install 'sb3-cbear[video]')"
                       ) from e
    except Exception as e:  # MuJoCo without an OpenGL backend fails in several ways (FatalError, AttributeError)
        env.close()
        raise CLIError(f"--record-video: {env_id} cannot render offscreen here ({type(e).__name__}: {first_message_line(e)}); "
                       f"MuJoCo envs need MUJOCO_GL=egl or MUJOCO_GL=osmesa (now {os.environ.get('MUJOCO_GL')})") from e
    if frame is None:
        env.close()
        raise CLIError(f"--record-video: {env_id} renders no rgb_array frames")
    from gymnasium.wrappers import RecordVideo

    return RecordVideo(env, video_folder=video_dir, name_prefix=prefix, episode_trigger=lambda _: True,
                       disable_logger=True)


def _check_video_folder(folder: str, prefix: str, overwrite: bool, model: str) -> None:
    """Refuse a ``--record-video`` folder holding this command's videos of an earlier run (RecordVideo would write over
    them) unless ``--overwrite``, and one where a video would replace the model itself.

    :param folder: the ``--record-video`` folder
    :param prefix: the videos' name prefix, ``<algo>-<env>``
    :param overwrite: ``--overwrite`` was given
    :param model: the model file (an input: never written over)
    """
    if not os.path.isdir(folder):
        return
    earlier = sorted(f for f in os.listdir(folder) if f.startswith(f"{prefix}-episode-") and f.endswith(".mp4"))
    for name in earlier:
        refuse_own_input(os.path.join(folder, name), {"the model": model}, "choose another --record-video folder")
    if earlier and not overwrite:
        raise CLIError(f"--record-video {folder} holds videos of an earlier run ({earlier[0]}, ...); pass --overwrite "
                       "to replace them, or choose another folder")


def _load_for_env(args: argparse.Namespace, env_id: str, device: str) -> tuple[Any, str]:
    """Load the model and check it against ``--env`` before the env that runs it is made (``--record-video`` would
    make its folder): the id, the spaces, then the env the model was trained on.

    :return: the model and its algorithm's name
    :raises CLIError: an unknown env, other spaces, or another env than the model's without --allow-env-mismatch
    """
    from sb3_cbear.collect import make_box_env
    from sb3_cbear.common.evaluation import check_env_spaces

    probe = make_box_env(env_id)  # an unknown id or discrete actions: the one-line CollectError
    try:
        model, algo = load_cli_model(args.model, args.algo, None, device)
        try:
            check_env_spaces(model, probe)
        except ValueError as e:
            raise CLIError(f"--env {env_id}: {first_message_line(e)}") from e
    finally:
        probe.close()
    # after the id and the spaces (those errors say more), before any episode
    model_env_mismatch(env_id, args.model, args.allow_env_mismatch)
    return model, algo


def cmd_enjoy(args: argparse.Namespace) -> int:
    check_model_file(args.model)
    if args.deterministic and args.stochastic:
        raise CLIError("--deterministic and --stochastic exclude each other")
    device = "cpu" if args.device == AUTO else args.device
    check_device(device)
    env_id = args.env if args.env != AUTO else recorded_env(args.model)
    if args.record_video is not None:
        if os.path.exists(args.record_video) and not os.path.isdir(args.record_video):
            raise CLIError(f"--record-video {args.record_video}: not a folder")
        if not os.environ.get("DISPLAY"):
            if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
                os.environ["MUJOCO_GL"] = "egl"  # offscreen; read when mujoco is imported (by gym.make below)
            # pygame (classic control) draws rgb_array frames on a plain Surface: no video device, and without this
            # SDL prints "error: XDG_RUNTIME_DIR is invalid" on a headless machine
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame's greeting would go into enjoy's output
    algo = args.algo if args.algo != AUTO else (detect_algo(args.model) or "model")
    prefix = f"{algo}-{env_id.replace('/', '-')}"
    if args.record_video is not None:
        _check_video_folder(args.record_video, prefix, args.overwrite, args.model)
    model, algo = _load_for_env(args, env_id, device)
    env = _enjoy_env(env_id, args.record_video, args.max_episode_steps, prefix)
    try:
        deterministic = not args.stochastic
        print(f"{type(model).__name__} ({args.model}) on {env_id}, {args.episodes} episode(s), "
              f"{'deterministic' if deterministic else 'stochastic'} actions", flush=True)
        returns = []
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=args.seed if episode == 0 else None)
            total, length, done = 0.0, 0, False
            while not done:
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                length += 1
                done = terminated or truncated
            returns.append(total)
            print(f"episode {episode + 1}: return {total:.2f}, length {length}", flush=True)
    finally:
        env.close()  # RecordVideo writes the last episode's file here
    import numpy as np

    print(f"mean return over {len(returns)} episode(s): {np.mean(returns):.2f} ± {np.std(returns):.2f}")
    if args.record_video is not None:
        videos = sorted(f for f in os.listdir(args.record_video) if f.startswith(prefix) and f.endswith(".mp4"))
        print(f"videos:  {args.record_video} ({', '.join(videos)})")
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear enjoy``."""
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--env", default=AUTO, help="Gymnasium env id; auto = the env recorded in the zip by train, else "
                   "the env of results.json next to the model")
    p.add_argument("--allow-env-mismatch", action="store_true", help=MODEL_MISMATCH_HELP)
    p.add_argument("-n", "--n-episodes", dest="episodes", type=positive_int, default=5, help="episodes to run")
    p.add_argument("--record-video", default=None, metavar="DIR",
                   help="write <DIR>/<algo>-<env>-episode-<k>.mp4 for every episode (default: no video); a folder "
                   "holding such videos of an earlier run is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the videos of an earlier run in --record-video")
    p.add_argument("--max-episode-steps", type=positive_int, default=None,
                   help="end each episode after K steps (default: the env's own time limit)")
    p.add_argument("--deterministic", action="store_true",
                   help="the deterministic policy (what enjoy uses unless --stochastic; kept for rl-zoo's spelling)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the first episode's reset")
    p.add_argument("--device", type=device_arg, default=AUTO, help="torch device: auto (= cpu), cpu, cuda or cuda:N")


COMMAND = Command(
    "enjoy",
    help="run a saved model in its env, print each episode's return, optionally record videos",
    description="""
    Run a saved model in its env (the one recorded in the zip unless --env is given) for -n episodes and print each
    episode's return and length (rl-zoo's enjoy.py). --record-video DIR writes one MP4 per episode through gymnasium's
    RecordVideo (rgb_array rendering, no display needed; it needs moviepy, and pygame for the classic-control envs: pip
    install 'sb3-cbear[video]'). MuJoCo envs render offscreen with MUJOCO_GL=egl, set when MUJOCO_GL is unset and there
    is no display (set MUJOCO_GL=osmesa where EGL is missing).
    """,
    add_arguments=_add_arguments,
    run=cmd_enjoy,
)
add_parser = COMMAND.add_parser
