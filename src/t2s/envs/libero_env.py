"""One LIBERO environment for (suite, task): cameras, image size, render profile, seed.

Conventions used everywhere in t2s (demos, features, evaluation):
- images are upright (robosuite's "opencv" image convention; the simulator itself renders
  them flipped, which robosuite calls "opengl");
- episodes reset without rebuilding the simulation (robosuite's ``hard_reset=False``);
- placements sampled by the environment are seeded per episode through ``reset(seed=...)``.
"""

from __future__ import annotations

import contextlib
import io
import sys
import types
from dataclasses import dataclass

import numpy as np

from t2s import T2SError
from t2s.envs.gl import configure_gl, make_current
from t2s.envs.suites import TaskSpec, evaluation_init_states, get_task

IMAGE_CONVENTION = "opencv"  # upright; recorded in every dataset as macros_image_convention
CAMERA_NAMES = ("agentview", "robot0_eye_in_hand")
CONTROL_FREQ = 20
CONTROLLER = "OSC_POSE"


@dataclass(frozen=True)
class EnvConfig:
    """Everything that changes what an environment shows or how it behaves."""

    cameras: bool = True
    image_size: int = 128
    render_profile: str = "fast"
    # Std (rad) of the Gaussian noise robosuite adds to the robot's joints at each reset
    # (its "default"). LIBERO's wrapper turns it off, but LIBERO's evaluation init states
    # do vary the arm (~0.01-0.02 rad): demos from one exact pose do not cover them.
    robot_init_noise: float = 0.02


#: Where each observation of a LIBERO demo file comes from in a robosuite observation
#: (demos, features and evaluation all read observations through this one table).
OBS_SOURCES = {
    "agentview_rgb": "agentview_image",
    "eye_in_hand_rgb": "robot0_eye_in_hand_image",
    "joint_states": "robot0_joint_pos",
    "gripper_states": "robot0_gripper_qpos",
    "ee_pos": "robot0_eef_pos",
    "eef_quat": "robot0_eef_quat",
}


def _import_robosuite() -> None:
    """Import robosuite after the GL back-end is chosen, with t2s's conventions set."""
    configure_gl()
    # robosuite warns on every import unless a private macro file exists; t2s uses the
    # defaults on purpose, so an empty one is registered.
    sys.modules.setdefault("robosuite.macros_private", types.ModuleType("robosuite.macros_private"))
    import robosuite.macros as macros

    macros.IMAGE_CONVENTION = IMAGE_CONVENTION


class LiberoEnv:
    """A LIBERO task environment with t2s's conventions; ``raw`` is robosuite's env."""

    def __init__(self, task: TaskSpec, config: EnvConfig = EnvConfig(), seed: int = 0):
        from t2s.envs.render_profiles import apply_render_profile, check_render_profile

        check_render_profile(config.render_profile)
        _import_robosuite()
        from libero.libero.envs.env_wrapper import ControlEnv

        self.task = task
        self.config = config
        self.seed = seed
        #: What LIBERO's ControlEnv is built with, every argument spelled out (``serialize``).
        self.control_kwargs = dict(
            bddl_file_name=task.bddl_file,
            robots=["Panda"],
            controller=CONTROLLER,
            initialization_noise=(
                {"magnitude": config.robot_init_noise, "type": "gaussian"} if config.robot_init_noise > 0 else None
            ),
            use_camera_obs=config.cameras,
            has_renderer=False,
            has_offscreen_renderer=config.cameras,
            camera_names=list(CAMERA_NAMES),
            camera_heights=config.image_size,
            camera_widths=config.image_size,
            camera_depths=False,
            control_freq=CONTROL_FREQ,
            hard_reset=False,
        )
        np.random.seed(seed)
        with contextlib.redirect_stdout(io.StringIO()):
            self._wrapper = ControlEnv(**self.control_kwargs)
        # t2s ends its episodes itself (success, or its own step cap: eval.max_steps, the
        # experts'). robosuite's horizon of 1000 steps would otherwise end a longer episode
        # under it with an exception instead of a timeout. Set on the live env, not in
        # control_kwargs, so the demo files' env_args stay LIBERO's.
        self._wrapper.env.ignore_done = True
        apply_render_profile(self._wrapper.env, config.render_profile)
        # robosuite shows its site markers (e.g. the green grip site) until the first
        # reset; hide them now so a set_state right after creation renders like any other.
        self.raw.visualize(vis_settings={vis: False for vis in self.raw._visualizations})

    def serialize(self) -> dict:
        """The ``env_args`` a LIBERO demo file stores: what rebuilds this env's simulation.

        ``env_kwargs`` are the arguments LIBERO's problem class receives (its scripts
        rebuild an env from a file with ``TASK_MAPPING[problem_name](**env_kwargs)``):
        ControlEnv's, with the controller's name expanded to its config as ControlEnv does.
        The render profile and the fixture placement at reset are t2s's own and are not
        arguments (a file records its profile in ``t2s_render_profile``).
        """
        import robosuite

        env_kwargs = {k: v for k, v in self.control_kwargs.items() if k != "controller"}
        env_kwargs["controller_configs"] = robosuite.load_controller_config(default_controller=CONTROLLER)
        return {"type": 1, "env_name": type(self.raw).__name__, "problem_name": self._wrapper.problem_name,
                "bddl_file": self.task.bddl_file, "env_kwargs": env_kwargs}

    # -- properties -----------------------------------------------------------------
    @property
    def raw(self):
        """robosuite's environment (for privileged state: sim, objects, sites)."""
        return self._wrapper.env

    @property
    def sim(self):
        return self._wrapper.env.sim

    @property
    def language(self) -> str:
        return self._wrapper.language_instruction

    # -- episodes -------------------------------------------------------------------
    def make_gl_current(self) -> None:
        """Make this env's GL context current (every method that renders calls it first)."""
        make_current(self.sim)

    def reset(self, seed: int | None = None) -> dict:
        """A new episode from a placement the environment samples (seeded if given)."""
        if seed is not None:
            np.random.seed(seed)
        self.make_gl_current()
        self._unplace_fixtures()
        obs = self._wrapper.reset()
        self._forget_gripper_command()
        return obs

    def _unplace_fixtures(self) -> None:
        """Put the fixtures back at the origin, where a freshly built model has them.

        LIBERO samples objects that start on a fixture's region (the bowl on the stove or
        in the drawer) at ``fixture_pos + R(fixture_quat) @ site_xpos``, reading the site
        from the simulator as if the fixture still stood at the origin. That holds for a
        rebuilt model only: without the rebuild the sites are where the last episode put
        the fixture, so such objects were dropped from twice the height and twice the
        distance (libero_spatial task 7: off the table, every seed), and the placement
        depended on the previous episode.
        """
        model = self.sim.model
        for fixture in self.raw.fixtures_dict.values():
            body = model.body_name2id(fixture.root_body)
            model.body_pos[body] = 0.0
            model.body_quat[body] = (1.0, 0.0, 0.0, 0.0)

    def reset_to(self, state: np.ndarray, seed: int = 0) -> dict:
        """A new episode from a flattened MuJoCo state (e.g. an evaluation init state).

        The seed matters: the reset places LIBERO's fixtures (see :meth:`fixture_layout`),
        which the state does not contain.
        """
        self.reset(seed=seed)
        return self.set_state(state)

    def fixture_layout(self) -> np.ndarray:
        """Poses (nbody × 7: pos, quat) of the bodies as the last reset placed them.

        LIBERO places its fixtures (cabinet, stove, wine rack: up to ~2 cm) by editing the
        model, not the MuJoCo state, so a flattened state alone does not fix the scene.
        ``reset(seed)`` reproduces both; demos record this layout to check their replays.
        """
        model = self.sim.model
        return np.concatenate([model.body_pos, model.body_quat], axis=1).copy()

    def _forget_gripper_command(self) -> None:
        """Start each episode with the gripper command a freshly built env has.

        robosuite's gripper integrates its commands in ``current_action``, set only when
        the model is built; a reset without rebuild would carry the last episode's value
        into the next one, making an episode depend on the episodes run before it.
        """
        for robot in self.raw.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)

    def set_state(self, state: np.ndarray) -> dict:
        """Jump to a flattened MuJoCo state and return its observation (no reset)."""
        expected = self.sim.get_state().flatten().shape[0]
        if np.shape(state) != (expected,):
            raise T2SError(
                f"state has shape {np.shape(state)} but {self.task.suite} task "
                f"{self.task.task_id} needs ({expected},): is it from another task?"
            )
        self.make_gl_current()
        return self._wrapper.regenerate_obs_from_state(np.asarray(state, dtype=np.float64))

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        self.make_gl_current()
        return self._wrapper.step(np.asarray(action, dtype=np.float64))

    def get_state(self) -> np.ndarray:
        return self._wrapper.get_sim_state().copy()

    def success(self) -> bool:
        return bool(self._wrapper.check_success())

    def close(self) -> None:
        # robosuite frees the MuJoCo render buffers in the *current* GL context: make it ours.
        self.make_gl_current()
        self._wrapper.close()

    def __enter__(self) -> LiberoEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_env(
    suite: str,
    task_id: int,
    *,
    cameras: bool = True,
    image_size: int = 128,
    render_profile: str = "fast",
    seed: int = 0,
    robot_init_noise: float = EnvConfig.robot_init_noise,
) -> LiberoEnv:
    """The one way t2s creates a LIBERO environment."""
    if image_size < 8:
        raise T2SError(f"image size {image_size} is too small; use at least 8 (LIBERO uses 128)")
    config = EnvConfig(cameras=cameras, image_size=image_size, render_profile=render_profile,
                       robot_init_noise=robot_init_noise)
    return LiberoEnv(get_task(suite, task_id), config, seed=seed)


__all__ = ["CAMERA_NAMES", "EnvConfig", "LiberoEnv", "make_env", "evaluation_init_states"]
