"""The update schedule of openai/maddpg, the base of the paper's public RMAAC code.

openai/maddpg's ``update`` returns unless ``len(buffer) >= batch_size * max_episode_len`` (the
warm-up) and ``train_step % 100 == 0``. So the first round comes at the first multiple of 100 frames
at or after the warm-up, then one round every 100 frames, and nothing is made up for the frames of
the warm-up. Counting rounds from the frame total alone (instead of a running counter) keeps a
resumed run on the same schedule: nothing but ``frames`` and ``rounds`` is needed.
"""

from __future__ import annotations

__all__ = ["update_rounds_due"]


def update_rounds_due(frames: int, *, warmup_frames: int, frames_per_update: int) -> int:
    """How many update rounds have come due after ``frames`` collected env frames.

    A round is due at every frame count ``k * frames_per_update`` (k >= 1) that is >= ``warmup_frames``.

    Examples:
        >>> update_rounds_due(25_599, warmup_frames=25_600, frames_per_update=100)
        0
        >>> update_rounds_due(25_600, warmup_frames=25_600, frames_per_update=100)
        1
        >>> update_rounds_due(250_000, warmup_frames=25_600, frames_per_update=100)  # 10,000 CN episodes
        2245
    """
    for name, value in (("frames", frames), ("warmup_frames", warmup_frames)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an integer >= 0; got {value!r}")
    if isinstance(frames_per_update, bool) or not isinstance(frames_per_update, int) or frames_per_update < 1:
        raise ValueError(f"frames_per_update must be an integer >= 1; got {frames_per_update!r}")
    if frames < warmup_frames:
        return 0
    first = max(1, -(-warmup_frames // frames_per_update))  # the first k with k * frames_per_update >= warm-up
    return max(0, frames // frames_per_update - first + 1)
