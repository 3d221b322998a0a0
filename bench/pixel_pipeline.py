"""Pixel-pipeline throughput: this project's cart-pole pixel env against the naive TorchRL path.

Both run the same number of random-action steps of gymnasium's ``CartPole-v1`` with rendering,
in one process, on one core (``torch.set_num_threads(1)``), and produce the same observation: two
stacked 64 x 64 RGB frames.

- ours: :func:`torchrl_devdagger.envs.make_cartpole_env` (``from_pixels=True``): the uint8 frame is
  resized with antialiasing before it becomes float, then ``CatFrames`` stacks 64 x 64 frames.
- naive: ``ToTensorImage`` (float ``[3, 400, 600]``) + ``CatFrames`` at full resolution, then a
  resize of the stacked frames to 64 x 64 (TorchRL's ``Resize`` needs torchvision, which does not
  import beside this torch, so the same torch interpolation stands in for it).
- fast: ``make_cartpole_env(from_pixels=True, renderer="fast")``: ``RenderFrames`` draws the 64 x 64
  frame from the state (:func:`torchrl_devdagger.envs.render_cartpole`), gymnasium renders nothing.

Then the TorchRL env against a bare gymnasium loop, in the same run: ``gymnasium.make("CartPole-v1",
render_mode="rgb_array")``, ``step`` + ``render()`` (and ``reset`` + ``render()`` at an episode's end),
the same antialiased uint8 -> 64 x 64 float resize as ``ResizeFrames`` and the two-frame stack, in
plain torch. Both run the same actions in alternating rounds; each rate is the median over the
rounds, and the ratio is the TorchRL env's cost per step over the bare loop's (target <= 1.5x).
The bare loop's frames are checked bit for bit against the env's. The same rounds time the env with
``crop="follow_cart"`` (``FollowCartCrop`` before the resize) against the whole-frame env. A last line splits one bare
step into gymnasium's ``step``, its ``render()`` and the resize + stack (median ms of single calls,
``_timing.median_ms``) beside the median TorchRL step.

Then the renderers alone, in frames/s: gymnasium's ``render()`` + ``ResizeFrames`` (one frame a
call), and ``render_cartpole`` for one state a call and for a batch of 64 states a call
(frames/s = 64 x calls/s; target >= 5000 frames/s on one thread).

Usage: ``python bench/pixel_pipeline.py [--steps 1000] [--rounds 10] [--quick]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torchrl.envs import CatFrames, Compose, GymEnv, StepCounter, ToTensorImage, TransformedEnv  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import median_ms  # noqa: E402

from torchrl_devdagger.envs import ResizeFrames, make_cartpole_env, render_cartpole  # noqa: E402


def make_naive_env(seed: int) -> TransformedEnv:
    env = TransformedEnv(
        GymEnv("CartPole-v1", from_pixels=True, pixels_only=False, categorical_action_encoding=True),
        Compose(
            StepCounter(),
            ToTensorImage(in_keys=["pixels"]),
            CatFrames(N=2, dim=-3, in_keys=["pixels"]),
            ResizeFrames(64, in_keys=["pixels"], channels_last=False),
        ),
    )
    env.set_seed(seed)
    return env


def steps_per_second(env, steps: int, seed: int) -> tuple[float, torch.Size]:
    generator = torch.Generator().manual_seed(seed)
    actions = torch.randint(2, (steps,), generator=generator)
    td = env.reset()
    for i in range(10):  # warm-up: first renders allocate pygame surfaces
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    start = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    elapsed = time.perf_counter() - start
    return steps / elapsed, td["pixels"].shape


class BareGymnasiumLoop:
    """The same work as the pixel env, without TorchRL: gymnasium step + render, resize, stack.

    Seeded so that its states follow the TorchRL env's (``GymEnv.set_seed`` reseeds gymnasium with
    one reset, then the env's first reset draws the next initial state).
    """

    def __init__(self, seed: int, size: int = 64, frames: int = 2):
        import gymnasium

        self.env = gymnasium.make("CartPole-v1", render_mode="rgb_array")
        self.size, self.frames = size, frames
        self.env.reset(seed=seed)
        self.reset()

    def resize(self, image) -> torch.Tensor:
        """ResizeFrames' resize of one rendered ``[H, W, 3]`` uint8 frame, by hand."""
        image = torch.from_numpy(image).permute(2, 0, 1).unsqueeze(0)
        size = (self.size, self.size)
        small = F.interpolate(image, size=size, mode="bilinear", antialias=True, align_corners=False)
        return small[0].to(torch.float32).div_(255.0)

    def frame(self) -> torch.Tensor:
        return self.resize(self.env.render())

    def reset(self) -> None:
        self.env.reset()
        self.stack = self.frame().repeat(self.frames, 1, 1)

    @staticmethod
    def inputs(actions: list[int]) -> list[int]:
        return actions

    def run(self, actions: list[int]) -> None:
        env, channels = self.env, 3
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            self.stack = torch.cat((self.stack[channels:], self.frame()))  # the step's own frame
            if terminated or truncated:
                self.reset()


class TorchRLLoop:
    """``step_and_maybe_reset`` of a TorchRL env, resumable round after round."""

    def __init__(self, env):
        self.env = env
        self.td = env.reset()

    @staticmethod
    def inputs(actions: list[int]) -> list[torch.Tensor]:
        return list(torch.tensor(actions).unbind())

    def run(self, actions: list[torch.Tensor]) -> None:
        env, td = self.env, self.td
        for action in actions:
            td["action"] = action
            _, td = env.step_and_maybe_reset(td)
        self.td = td

    @property
    def stack(self) -> torch.Tensor:
        return self.td["pixels"]


def bare_matches_env(seed: int, steps: int = 60) -> bool:
    """Whether the bare loop's stacked frames equal the TorchRL env's, bit for bit, step by step."""
    actions = torch.randint(2, (steps,), generator=torch.Generator().manual_seed(seed + 1)).tolist()
    bare, ours = BareGymnasiumLoop(seed), TorchRLLoop(make_cartpole_env(from_pixels=True, seed=seed))
    same = torch.equal(bare.stack, ours.stack)
    for action in actions:
        bare.run(bare.inputs([action]))
        ours.run(ours.inputs([action]))
        same = same and torch.equal(bare.stack, ours.stack)
    return same


def interleaved_steps_per_second(loops: dict, steps: int, seed: int, rounds: int = 5) -> dict[str, float]:
    """Median steps/s of each loop over ``rounds`` rounds, the loops taking turns each round."""
    per_round = max(steps // rounds, 20)
    actions = torch.randint(2, (rounds * per_round + 10,), generator=torch.Generator().manual_seed(seed)).tolist()
    for loop in loops.values():
        loop.run(loop.inputs(actions[:10]))  # warm-up: first renders allocate pygame surfaces
    rates = {name: [] for name in loops}
    for r in range(rounds):
        chunk = actions[10 + r * per_round : 10 + (r + 1) * per_round]
        for name, loop in loops.items():
            inputs = loop.inputs(chunk)
            start = time.perf_counter()
            loop.run(inputs)
            rates[name].append(per_round / (time.perf_counter() - start))
    return {name: sorted(rs)[len(rs) // 2] for name, rs in rates.items()}


def per_step_parts_ms(seed: int, reps: int) -> dict[str, float]:
    """Median ms of single calls: the bare loop's parts and one TorchRL env step."""
    bare = BareGymnasiumLoop(seed)
    env = bare.env
    actions = torch.randint(2, (reps + 40,), generator=torch.Generator().manual_seed(seed)).tolist()
    ours_actions = iter(TorchRLLoop.inputs(actions))
    actions = iter(actions)

    def gym_step():
        _, _, terminated, truncated, _ = env.step(next(actions))
        if terminated or truncated:
            env.reset()

    image = env.render()

    def resize_and_stack():
        bare.stack = torch.cat((bare.stack[3:], bare.resize(image)))

    ours = TorchRLLoop(make_cartpole_env(from_pixels=True, seed=seed))
    return {
        "step": median_ms(gym_step, reps),
        "render": median_ms(env.render, reps),
        "resize+stack": median_ms(resize_and_stack, reps),
        "torchrl": median_ms(lambda: ours.run([next(ours_actions)]), reps),
    }


def random_states(n: int, seed: int) -> torch.Tensor:
    """``n`` valid cart-pole states (|x| < 2.4, |theta| < 0.21)."""
    generator = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 4, generator=generator)
    states[:, 0] = (torch.rand(n, generator=generator) * 2 - 1) * 2.39
    states[:, 2] = (torch.rand(n, generator=generator) * 2 - 1) * 0.209
    return states


def renderer_frames_per_second(reps: int, seed: int) -> dict[str, float]:
    """frames/s of gymnasium's render + ResizeFrames and of render_cartpole (B = 1 and B = 64)."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    states = random_states(64, seed)
    env = CartPoleEnv(render_mode="rgb_array")
    env.reset(seed=seed)
    resize = ResizeFrames(64)
    gym_states = iter(states.double().numpy().tolist() * (reps + 40))

    def gymnasium_frame():
        env.state = gym_states.__next__()
        return resize._apply_transform(torch.from_numpy(env.render()))

    singles = iter(list(states) * (reps + 40))
    result = {
        "gymnasium": 1e3 / median_ms(gymnasium_frame, reps),
        "fast B=1": 1e3 / median_ms(lambda: render_cartpole(next(singles)), reps),
        "fast B=64": 64e3 / median_ms(lambda: render_cartpole(states), reps),
    }
    env.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds of the bare/TorchRL comparison")
    parser.add_argument("--quick", action="store_true", help="200 steps and 100 renderer calls per path")
    args = parser.parse_args()
    if args.quick:
        args.steps = min(args.steps, 200)
    torch.set_num_threads(1)

    ours, ours_shape = steps_per_second(make_cartpole_env(from_pixels=True, seed=args.seed), args.steps, args.seed)
    naive, naive_shape = steps_per_second(make_naive_env(args.seed), args.steps, args.seed)
    fast, fast_shape = steps_per_second(
        make_cartpole_env(from_pixels=True, renderer="fast", seed=args.seed), args.steps, args.seed
    )
    assert ours_shape == naive_shape == fast_shape, (ours_shape, naive_shape, fast_shape)
    print(f"pixel pipeline, CartPole-v1, {args.steps} steps each, 1 thread, pixels {tuple(ours_shape)}")
    print(f"{'path':<44}{'steps/s':>10}")
    print(f"{'ours (resize uint8 -> float, CatFrames 64px)':<44}{ours:>10.1f}")
    print(f"{'naive (ToTensorImage + CatFrames full, resize)':<44}{naive:>10.1f}")
    print(f"ratio ours / naive: {ours / naive:.1f}x   target: ours >= 250 steps/s -> {'met' if ours >= 250 else 'NOT met'}")
    print(f"{'fast (RenderFrames from state, CatFrames)':<44}{fast:>10.1f}")
    print(f"ratio fast / ours: {fast / ours:.1f}x")

    loops = {
        "bare": BareGymnasiumLoop(args.seed),
        "torchrl": TorchRLLoop(make_cartpole_env(from_pixels=True, seed=args.seed)),
        "follow_cart": TorchRLLoop(make_cartpole_env(from_pixels=True, crop="follow_cart", seed=args.seed)),
    }
    vs = interleaved_steps_per_second(loops, args.steps, args.seed, rounds=args.rounds)
    ratio = vs["bare"] / vs["torchrl"]
    same = bare_matches_env(args.seed)
    print(f"TorchRL env against a bare gymnasium loop, same run, {args.rounds} alternating rounds, median steps/s")
    print(f"{'path':<44}{'steps/s':>10}")
    print(f"{'bare (gymnasium step+render, resize, stack)':<44}{vs['bare']:>10.1f}")
    print(f"{'torchrl (make_cartpole_env, pixels)':<44}{vs['torchrl']:>10.1f}")
    print(
        f"ratio torchrl cost / bare cost: {ratio:.2f}x   target: <= 1.5x -> {'met' if ratio <= 1.5 else 'NOT met'}"
        f"   (same pixels as the env: {'yes' if same else 'NO'})"
    )
    print(
        f"{'torchrl, crop=follow_cart (FollowCartCrop)':<44}{vs['follow_cart']:>10.1f}\n"
        f"ratio follow_cart cost / whole-frame cost: {vs['torchrl'] / vs['follow_cart']:.2f}x"
    )
    parts = per_step_parts_ms(args.seed, 100 if args.quick else 300)
    bare_ms = parts["step"] + parts["render"] + parts["resize+stack"]
    print(
        f"per step, median of single calls: gymnasium step {parts['step']:.3f} ms + render() {parts['render']:.3f} ms"
        f" + resize and stack {parts['resize+stack']:.3f} ms = {bare_ms:.3f} ms bare"
        f" (render {parts['render'] / bare_ms:.0%}); TorchRL step {parts['torchrl']:.3f} ms,"
        f" {parts['torchrl'] - bare_ms:+.3f} ms over bare"
    )

    rates = renderer_frames_per_second(100 if args.quick else 500, args.seed)
    print("renderers alone, 64 x 64 RGB frames, 1 thread")
    print(f"{'renderer':<44}{'frames/s':>10}")
    print(f"{'gymnasium render() + ResizeFrames, 1 a call':<44}{rates['gymnasium']:>10.1f}")
    print(f"{'render_cartpole, 1 state a call':<44}{rates['fast B=1']:>10.1f}")
    print(f"{'render_cartpole, 64 states a call':<44}{rates['fast B=64']:>10.1f}")
    met = "met" if rates["fast B=64"] >= 5000 else "NOT met"
    print(
        f"ratio fast B=64 / gymnasium: {rates['fast B=64'] / rates['gymnasium']:.1f}x, "
        f"fast B=1 / gymnasium: {rates['fast B=1'] / rates['gymnasium']:.1f}x   "
        f"target: fast B=64 >= 5000 frames/s -> {met}"
    )


if __name__ == "__main__":
    main()
