"""The ``env``, ``expert`` and ``protocol`` groups: how the task's env is observed, who labels it, how it is evaluated."""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.config._base import ConfigBase, as_group, check_device

__all__ = [
    "CROP_NAMES",
    "EXPERT_NAMES",
    "NONFINITE_MODES",
    "PROTOCOLS",
    "PROTOCOL_NAMES",
    "RENDERERS",
    "EnvConfig",
    "ExpertConfig",
    "ProtocolConfig",
]

#: How pixel frames are made: gymnasium's pygame renderer + resize, or drawn from the state in torch.
RENDERERS = ("gymnasium", "fast")
#: The named crops of cart-pole's frame: its cart band, or a window that follows the cart (gymnasium's renderer).
CROP_NAMES = ("cart", "follow_cart")
#: What a nan/inf in the state does: stop the run, or end that episode and go on.
NONFINITE_MODES = ("raise", "skip_episode")
#: The evaluation protocols (presets in :data:`PROTOCOLS`): cart-pole's two, and one per shipped task.
PROTOCOL_NAMES = ("paper", "standard", "pendulum", "mountain_car", "lunar_lander")
#: The shipped experts (which env each is for: :data:`~torchrl_devdagger.config.task.TASK_EXPERTS`).
EXPERT_NAMES = ("pid", "pd", "lqr", "pendulum_swingup", "mountain_car", "lunar_lander_heuristic")
MAX_FRAMES = 16
MAX_FRAME_SIZE = 1024


@dataclasses.dataclass
class EnvConfig(ConfigBase):
    """The ``env`` group: how the task's env (``task.env``) is observed and run.

    Attributes:
        from_pixels: the novice sees two stacked rendered frames (``"pixels"``), not the state.
        frame_size: side of the square frames, in [8, 1024].
        frames: frames stacked on the channel axis, in [1, 16].
        crop: ``null`` (the whole frame), ``cart`` (the band holding the cart and pole), ``follow_cart`` (a window
            centred on the cart, found in each frame; ``renderer=gymnasium``) or ``[top, left, height, width]``
            (cart-pole only).
        renderer: ``gymnasium`` (its pygame renderer) or ``fast`` (torch, drawn from the cart-pole state).
        previous_action: from pixels, the action executed on the last step is appended to the frames as
            constant planes (one per action entry; ``PreviousActionPlanes``): the push two frames do not show.
        on_nonfinite: a nan/inf state: ``raise`` (stop, naming the step) or ``skip_episode``.
        device: where the env runs (``null``: the CPU).
    """

    _group: ClassVar[str] = "env"

    from_pixels: bool = False
    frame_size: int = 64
    frames: int = 2
    crop: Any = None
    renderer: str = "gymnasium"
    previous_action: bool = False
    on_nonfinite: str = "raise"
    device: Optional[str] = None

    def validate(self) -> None:
        name = self.label
        self.from_pixels = check_bool(name("from_pixels"), self.from_pixels)
        self.frame_size = check_int(name("frame_size"), self.frame_size, minimum=8, maximum=MAX_FRAME_SIZE)
        self.frames = check_int(name("frames"), self.frames, minimum=1, maximum=MAX_FRAMES)
        if isinstance(self.crop, (list, tuple)):
            self.crop = tuple(check_int(f"{name('crop')}[{i}]", v, minimum=0) for i, v in enumerate(self.crop))
            if len(self.crop) != 4:
                raise ValueError(f"{name('crop')}={list(self.crop)!r} is not allowed: pass [top, left, height, width], 'cart' or null.")
        elif self.crop is not None and self.crop not in CROP_NAMES:
            raise ValueError(
                f"{name('crop')}={self.crop!r} is not allowed: null, 'cart', 'follow_cart' or [top, left, height, width]."
            )
        self.renderer = check_choice(name("renderer"), self.renderer, RENDERERS)
        if self.from_pixels and self.crop == "follow_cart" and self.renderer != "gymnasium":
            raise ValueError(
                f"{name('crop')}=follow_cart with {name('renderer')}={self.renderer} is not allowed: the window finds "
                f"the cart in gymnasium's rendered frame. Set {name('renderer')}=gymnasium, or {name('crop')}=cart or null "
                "(the whole frame)."
            )
        self.previous_action = check_bool(name("previous_action"), self.previous_action)
        if self.device is not None:
            self.device = check_device(name("device"), self.device)
        if self.on_nonfinite not in NONFINITE_MODES:
            raise ValueError(
                f"{name('on_nonfinite')}={self.on_nonfinite!r} is not allowed: choose one of "
                f"{', '.join(map(repr, NONFINITE_MODES))} (raise: stop the run at a nan or inf state; skip_episode: "
                "end that episode and go on)."
            )

    @classmethod
    def from_dict(cls, cfg: Any = None, **overrides: Any) -> "EnvConfig":
        data = {**as_group(cls._group, cfg), **overrides}
        if "name" in data:
            raise ValueError(
                f"env.name={data['name']!r} is not allowed: the env is the task's (task=cartpole, continuous_cartpole, "
                "pendulum_swingup, lunar_lander, mountain_car, or task.env.id=<gymnasium id> / task.env._target_=<factory>)."
            )
        return super().from_dict(data)

    @property
    def pixel_shape(self) -> tuple[int, ...]:
        """The shape of the stacked frames (``"pixels"``), without action planes: see :meth:`novice_pixel_shape`."""
        return (3 * self.frames, self.frame_size, self.frame_size)

    def novice_pixel_shape(self, action_planes: int) -> tuple[int, ...]:
        """The shape of ``"pixels"`` a visual novice reads: the stacked frames, and ``action_planes`` planes more
        with ``previous_action`` (one per entry of the env's action, ``envs.action_plane_count``)."""
        extra = int(action_planes) if self.previous_action else 0
        return (3 * self.frames + extra, self.frame_size, self.frame_size)

    def env_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~torchrl_devdagger.envs.make_cartpole_env` this group sets."""
        kwargs: dict[str, Any] = {"from_pixels": self.from_pixels}
        if self.from_pixels:
            kwargs.update(frame_size=self.frame_size, frames=self.frames, crop=self.crop, renderer=self.renderer,
                          previous_action=self.previous_action)
        kwargs["on_nonfinite"] = self.on_nonfinite
        if self.device is not None:
            kwargs["device"] = self.device
        return kwargs


@dataclasses.dataclass
class ExpertConfig(ConfigBase):
    """The ``expert`` group: how the task's expert (``task.expert``) is called.

    Attributes:
        name: ``null`` (the task's expert) or a shipped expert for the task's env: ``pid`` (the paper's),
            ``pd`` or ``lqr`` on cart-pole, ``pendulum_swingup``, ``mountain_car``, ``lunar_lander_heuristic``.
        timeout_s: seconds one expert call may take (> 0) before it counts as failed; ``null``: no limit.
        retries: attempts after a failed call (then querying stops and the labels so far are kept).
    """

    _group: ClassVar[str] = "expert"

    name: Optional[str] = None
    timeout_s: Optional[float] = None
    retries: int = 0

    def validate(self) -> None:
        if self.name is not None:
            self.name = check_choice(self.label("name"), self.name, EXPERT_NAMES)
        if self.timeout_s is not None:
            try:
                self.timeout_s = check_positive(self.label("timeout_s"), self.timeout_s)
            except ValueError as error:
                raise ValueError(f"{error} Use null for no timeout.") from None
        self.retries = check_int(self.label("retries"), self.retries, minimum=0)


@dataclasses.dataclass
class ProtocolConfig(ConfigBase):
    """The ``protocol`` group: how a run trains and is evaluated (presets: :data:`PROTOCOLS`).

    Attributes:
        name: the protocol's name.
        max_steps: episode cap, training and evaluation.
        eval_random_action_prob: evaluation noise (a uniform random action replaces the policy's this often).
        eval_episodes: evaluation episodes per trained novice.
        train_frames: collection steps of a DAgger run.
        bc_demo_steps: expert steps a state-based behaviour-cloning run learns from.
        visual_bc_demo_steps: expert steps a visual behaviour-cloning run learns from.
    """

    _group: ClassVar[str] = "protocol"

    name: str = "standard"
    max_steps: int = 500
    eval_random_action_prob: float = 0.0
    eval_episodes: int = 20
    train_frames: int = 1000
    bc_demo_steps: int = 500
    visual_bc_demo_steps: int = 1000

    def validate(self) -> None:
        name = self.label
        self.name = check_choice(name("name"), self.name, PROTOCOL_NAMES)
        self.max_steps = check_int(name("max_steps"), self.max_steps, minimum=1)
        self.eval_random_action_prob = check_probability(name("eval_random_action_prob"), self.eval_random_action_prob)
        self.eval_episodes = check_int(name("eval_episodes"), self.eval_episodes, minimum=1)
        self.train_frames = check_int(name("train_frames"), self.train_frames, minimum=1)
        self.bc_demo_steps = check_int(name("bc_demo_steps"), self.bc_demo_steps, minimum=1)
        self.visual_bc_demo_steps = check_int(name("visual_bc_demo_steps"), self.visual_bc_demo_steps, minimum=1)


#: The two protocols (``protocol=paper`` or ``protocol=standard`` on a recipe's command line).
PROTOCOLS = {
    # the paper's Table 1: 100-step episodes, 10 x 100 training steps, evaluation noise 0.2, 10 trials a seed
    "paper": ProtocolConfig("paper", max_steps=100, eval_random_action_prob=0.2, eval_episodes=10,
                            train_frames=1000, bc_demo_steps=200, visual_bc_demo_steps=1000),
    # CartPole-v1 as shipped: 500-step episodes, no noise, 20 evaluation episodes
    "standard": ProtocolConfig("standard", max_steps=500, eval_random_action_prob=0.0, eval_episodes=20,
                               train_frames=1000, bc_demo_steps=500, visual_bc_demo_steps=1000),
    # Pendulum-v1 swing-up: gymnasium's 200-step episodes from random initial states, 10 training episodes
    "pendulum": ProtocolConfig("pendulum", max_steps=200, eval_random_action_prob=0.0, eval_episodes=20,
                               train_frames=2000, bc_demo_steps=1000, visual_bc_demo_steps=2000),
    # MountainCar-v0: gymnasium's 200-step cap (an episode that reaches the goal ends sooner)
    "mountain_car": ProtocolConfig("mountain_car", max_steps=200, eval_random_action_prob=0.0, eval_episodes=20,
                                   train_frames=2000, bc_demo_steps=1000, visual_bc_demo_steps=2000),
    # LunarLander-v3 (continuous): gymnasium's 1000-step cap; a landing takes 200-400 steps
    "lunar_lander": ProtocolConfig("lunar_lander", max_steps=1000, eval_random_action_prob=0.0, eval_episodes=20,
                                   train_frames=3000, bc_demo_steps=1500, visual_bc_demo_steps=3000),
}
