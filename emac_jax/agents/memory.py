"""Long-term memory P of the LLM expert: at most `capacity` retrospective-feedback entries per task, FIFO.

An entry is structured as in the paper's appendix: the step at which the plan failed, the environment's feedback
there, and the corrected (verified) plan. Everything is a fixed-size array, so the memory lives inside `jit` and
`vmap`: `push` writes entries for a batch of tasks at once (the oldest entry of a full task is dropped), and
`gather` returns a task's entries oldest first, ready to go back into the expert's prompt.

    mem = Memory.create(num_tasks=140, capacity=3, feedback_len=24, plan_len=64)
    mem = push(mem, task_ids, fail_step, feedback_tokens, plan_tokens, valid)   # valid: bool[B], verified replans
    entries = gather(mem, task_ids)                                               # oldest first, with a mask
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from emac_jax import checks

__all__ = ["Memory", "MemoryEntries", "push", "gather"]


@struct.dataclass
class Memory:
    """Attributes (N tasks, C = capacity slots each):
      fail_step: int32[N, C]; feedback: int32[N, C, Lf]; plan: int32[N, C, Lp] (0-padded tokens);
      filled: bool[N, C]; next_slot: int32[N], the slot the next entry overwrites (ring buffer per task);
      count: int32[N], entries ever pushed (so `min(count, C)` are held).
    """

    fail_step: jax.Array
    feedback: jax.Array
    plan: jax.Array
    filled: jax.Array
    next_slot: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, num_tasks: int, capacity: int = 3, feedback_len: int = 32, plan_len: int = 64) -> "Memory":
        for name, v in (("num_tasks", num_tasks), ("capacity", capacity), ("feedback_len", feedback_len),
                        ("plan_len", plan_len)):
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"Memory.create: {name} must be a positive int (got {v!r}).")
        return cls(
            fail_step=jnp.zeros((num_tasks, capacity), jnp.int32),
            feedback=jnp.zeros((num_tasks, capacity, feedback_len), jnp.int32),
            plan=jnp.zeros((num_tasks, capacity, plan_len), jnp.int32),
            filled=jnp.zeros((num_tasks, capacity), bool),
            next_slot=jnp.zeros((num_tasks,), jnp.int32),
            count=jnp.zeros((num_tasks,), jnp.int32),
        )

    @property
    def capacity(self) -> int:
        return self.filled.shape[-1]

    @property
    def num_tasks(self) -> int:
        return self.filled.shape[0]


@struct.dataclass
class MemoryEntries:
    """A batch of tasks' entries, oldest first: fail_step int32[B, C], feedback int32[B, C, Lf],
    plan int32[B, C, Lp], mask bool[B, C] (False on empty slots)."""

    fail_step: jax.Array
    feedback: jax.Array
    plan: jax.Array
    mask: jax.Array


def push(memory: Memory, task_ids, fail_step, feedback, plan, valid) -> Memory:
    """Adds one entry per row where `valid` (e.g. the replan was verified); a full task drops its oldest entry.

    Args:
      task_ids: int32[B]. fail_step: int32[B]. feedback: int32[B, Lf]. plan: int32[B, Lp]. valid: bool[B].
      Several rows may name the same task: they are applied in row order, as a sequence of pushes.
    """
    fn = "memory.push"
    (b,) = checks.check_rank(fn, "task_ids", task_ids, 1, "int32[B]")
    checks.check_shape(fn, "fail_step", fail_step, (b,), "int32[B]", "the batch of `task_ids`")
    checks.check_shape(fn, "feedback", feedback, (b, memory.feedback.shape[-1]), "int32[B, Lf]",
                        "Lf = the memory's feedback_len")
    checks.check_shape(fn, "plan", plan, (b, memory.plan.shape[-1]), "int32[B, Lp]", "Lp = the memory's plan_len")
    checks.check_shape(fn, "valid", valid, (b,), "bool[B]", "the batch of `task_ids`")

    def one(mem: Memory, row):
        tid, step, fb, pl, ok = row
        slot = mem.next_slot[tid]
        write = lambda arr, value: arr.at[tid, slot].set(jnp.where(ok, value, arr[tid, slot]))  # noqa: E731
        mem = mem.replace(
            fail_step=write(mem.fail_step, step),
            feedback=write(mem.feedback, fb),
            plan=write(mem.plan, pl),
            filled=write(mem.filled, True),
            next_slot=mem.next_slot.at[tid].set(jnp.where(ok, (slot + 1) % mem.capacity, slot)),
            count=mem.count.at[tid].add(ok.astype(jnp.int32)),
        )
        return mem, None

    rows = (task_ids.astype(jnp.int32), fail_step.astype(jnp.int32), feedback.astype(jnp.int32),
            plan.astype(jnp.int32), valid.astype(bool))
    memory, _ = jax.lax.scan(one, memory, rows)
    return memory


def gather(memory: Memory, task_ids) -> MemoryEntries:
    """The entries of each task in `task_ids: int32[B]`, oldest first (empty slots last, masked out)."""
    checks.check_rank("memory.gather", "task_ids", task_ids, 1, "int32[B]")
    c = memory.capacity
    held = jnp.minimum(memory.count[task_ids], c)  # [B]
    # oldest entry sits at next_slot when the task is full, else at slot 0
    start = jnp.where(memory.count[task_ids] >= c, memory.next_slot[task_ids], 0)
    order = (start[:, None] + jnp.arange(c)[None]) % c  # [B, C]
    pick = lambda arr: jnp.take_along_axis(arr[task_ids], order.reshape(*order.shape, *([1] * (arr.ndim - 2))),
                                           axis=1)  # noqa: E731
    mask = jnp.arange(c)[None] < held[:, None]
    return MemoryEntries(
        fail_step=jnp.where(mask, pick(memory.fail_step), 0),
        feedback=jnp.where(mask[..., None], pick(memory.feedback), 0),
        plan=jnp.where(mask[..., None], pick(memory.plan), 0),
        mask=mask,
    )
