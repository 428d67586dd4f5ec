"""Brains of one shape trained as one batched step (issue 26, "Many brains").

A 2 x 128 CartPole-sized round is a few dozen tiny PyTorch operations, and PyTorch's cost per
operation (~5-10 us on this CPU), not arithmetic, is most of its ~2.5 ms. So a training process
with many such brains stacks them: every brain's parameters are one row of a (brains, P)
tensor, its layers are views of that row batched with ``torch.baddbmm``, the targets, the
loss and its gradient (by hand, ``server/learning/dqn/handgrad.py``, as the solo path computes it),
the gradient clip, finiteness check and Polyak run once on the whole stack with a per-brain Gamma,
clip norm and Tau, and Adam is each learner's own (torch's functional Adam, the code its
``step`` runs) over the stacked rows and the learner's own moments and step counts, one call
per learning rate. Each brain keeps its own sample (drawn with its own rng by
``Learner._sample``), targets, loss and priorities, and after the call its own ``net``,
``target_net`` and ``optimizer`` hold what ``Learner.train_round`` would have left (within
float rounding: a batched matmul rounds in another order), so the solo path, checkpoints and
``weights()`` go on unchanged. The parameters are copied from the learners and back every
call, one foreach copy per network kind; the parameters' ``.grad``, which the solo path leaves
behind and nothing reads, is left as it was.

Batchable (``group_key``): vector brains (no frames) whose network is the plain or dueling MLP
of ``qnet.build_q_network``, on one device, with the same input width, layers, nodes, actions
and activation, the same Epochs and BatchSize, loss, Double DQN and whether a target network
exists; everything else (LearningRate and its decay, Gamma, GradClip, Tau or TargetUpdate,
prioritized replay and its alpha and beta, NSteps) may differ within a group. Not batchable:
image brains (their convolutions and frame stores; one such brain is already compute-bound)
and noisy nets (each step's noise is drawn per layer from each brain's own generator: exact
replay of that stream costs per-brain operations that would undo the gain).
"""

import math
import time
import weakref
from collections.abc import Hashable, Sequence

import torch
from torch import nn
from torch.optim.adam import adam as adam_update

from server.learning.dqn import handgrad, qnet
from server.learning.dqn.layers import DuelingHead
from server.learning.dqn.learner import Learner, Round, RoundOutcome, WeightsDiverged

# The Adam that ``qnet.adam`` builds: anything else is not what the batched update computes.
_ADAM_DEFAULTS = {"weight_decay": 0, "amsgrad": False, "maximize": False}
_CLIP_EPSILON = 1e-6  # torch.nn.utils.clip_grad_norm_'s: coefficient max / (norm + 1e-6)


def _parameters(net: nn.Module) -> list[torch.Tensor]:
    """``list(net.parameters())`` of a network ``handgrad.plan`` takes: 1.4 against 9.7 us here
    (``parameters()`` walks every submodule), paid for each brain's two networks a call."""
    return [
        t
        for module in net._modules.values()
        for m in ((module.value, module.advantage) if type(module) is DuelingHead else (module,))
        for t in m._parameters.values()
    ]


# Each learner's group key, with what it was computed from: a key is asked for every member of
# every batched round, and computing one (~27 us) was 7% of a 64-brain step.
_KEYS: "weakref.WeakKeyDictionary[Learner, tuple[tuple, Hashable | None]]" = (
    weakref.WeakKeyDictionary()
)


def group_key(learner: Learner) -> Hashable | None:
    """Equal for learners whose rounds ``train_together`` runs as one step; None for one it
    cannot batch (an image brain, one with demonstrations, noisy nets, an optimizer other
    than qnet.adam's). Computed again when the learner's tuning, networks, optimizer, frame
    store or demonstrations are new objects."""
    if not isinstance(learner, Learner):
        return None  # another algorithm's: its update is its own
    sources = (
        learner.hp,
        learner.net,
        learner.target_net,
        learner.optimizer,
        learner.frames,
        learner.demos.store,
    )
    known = _KEYS.get(learner)
    if known is not None and all(a is b for a, b in zip(known[0], sources, strict=True)):
        return known[1]
    key = _group_key(learner)
    _KEYS[learner] = (sources, key)
    return key


def _group_key(learner: Learner) -> Hashable | None:
    hp = learner.hp
    if learner.demos.store is not None:  # its large-margin term and demonstrations: its own step
        return None
    plan = handgrad.plan(learner.net) if learner.frames is None else None
    if plan is None:
        return None
    groups = learner.optimizer.param_groups
    if not isinstance(learner.optimizer, torch.optim.Adam) or len(groups) != 1:
        return None
    adam = groups[0]
    if any(adam[key] != value for key, value in _ADAM_DEFAULTS.items()):
        return None
    parameters = plan.parameters
    has_target = learner.target_net is not None
    return (
        parameters[0].device,
        parameters[0].dtype,
        tuple((type(m).__name__, getattr(m, "alpha", None)) for m in learner.net),
        tuple(tuple(p.shape) for p in parameters),
        hp.epochs,
        hp.batch_size,
        hp.loss_function == "huber",
        has_target,
        hp.double_dqn and has_target,  # without a target network Double DQN is plain max
        tuple(adam["betas"]),
        adam["eps"],
        adam["fused"],
        adam["foreach"],
        adam["capturable"],
    )


class _Stack:
    """A group's brains as rows: online and target parameters, each flat (brains, P) in the
    order of ``net.parameters()``, copied from the learners and back by ``scatter``; the
    per-brain scalars as (brains, 1) tensors. Adam's moments and step counts stay the
    learners' own tensors: the step updates them in place."""

    def __init__(self, learners: Sequence[Learner], rounds: Sequence[Round]):
        self.learners = list(learners)
        self.grad: torch.Tensor | None = None  # (brains, P), the epoch's gradient
        self.layers, parameters = handgrad.plan(self.learners[0].net)
        self.device = parameters[0].device
        self.shapes = [p.shape for p in parameters]
        self.sizes = [p.numel() for p in parameters]
        self.params = [_parameters(learner.net) for learner in self.learners]
        has_target = self.learners[0].target_net is not None
        self.target_params = (
            [_parameters(learner.target_net) for learner in self.learners] if has_target else []
        )
        with torch.no_grad():
            self.online = self._gather(self.params)
            self.target = self._gather(self.target_params) if has_target else None
        hps = [learner.hp for learner in self.learners]
        self.max_norm = self.column([hp.grad_clip if hp.grad_clip > 0 else math.inf for hp in hps])
        self.gamma = self.column([hp.gamma for hp in hps])
        batches = [r.batch for r in rounds]
        self.batch = qnet.TensorBatch(
            *(torch.stack([getattr(b, field) for b in batches]) for field in _FIELDS)
        )

    def __len__(self) -> int:
        return len(self.learners)

    def column(self, values: list[float]) -> torch.Tensor:
        """Per-brain values as a (brains, 1) tensor, to scale each brain's row."""
        return torch.tensor(values, device=self.device).unsqueeze(1)

    def _gather(self, rows: list[list[torch.Tensor]]) -> torch.Tensor:
        flat = torch.empty(len(rows), sum(self.sizes), device=self.device)
        torch._foreach_copy_(self.rows(flat), _tensor_major(rows))
        return flat

    def rows(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Every brain's every parameter as a view of ``flat``, parameter by parameter."""
        return [row for view in self.views(flat) for row in view.unbind(0)]

    def views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Each parameter of every brain, (brains, *shape), as a view of ``flat``."""
        return [
            part.view(len(self.learners), *shape)
            for part, shape in zip(flat.split(self.sizes, dim=1), self.shapes, strict=True)
        ]

    def forward(self, flat: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Q-values (brains, N, actions) of each brain's own states (brains, N, inputs)."""
        return handgrad.forward(self.layers, self.views(flat), states)[0]

    def scatter(self) -> None:
        """Copy the stacked parameters back into every learner's own networks."""
        with torch.no_grad():
            torch._foreach_copy_(_tensor_major(self.params), self.rows(self.online.detach()))
            if self.target is not None:
                torch._foreach_copy_(_tensor_major(self.target_params), self.rows(self.target))

    def adam_tensors(self) -> tuple[list[torch.Tensor], ...]:
        """Each brain's Adam moments and step counts, parameter by parameter, created as
        ``Adam._init_group`` creates them at a brain's first step."""
        moments = []
        for learner, params in zip(self.learners, self.params, strict=True):
            state = learner.optimizer.state
            if not state.get(params[0]):
                for p in params:
                    state[p]["step"] = torch.zeros((), dtype=_step_dtype(learner), device=p.device)
                    state[p]["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state[p]["exp_avg_sq"] = torch.zeros_like(
                        p, memory_format=torch.preserve_format
                    )
            moments.append([state[p] for p in params])
        return tuple(
            _tensor_major([[s[key] for s in row] for row in moments])
            for key in ("exp_avg", "exp_avg_sq", "step")
        )


def _step_dtype(learner: Learner) -> torch.dtype:
    """Adam's step counter: float32 for the fused kernel, the default dtype otherwise."""
    group = learner.optimizer.param_groups[0]
    return torch.float32 if group["fused"] or group["capturable"] else torch.get_default_dtype()


def _tensor_major(rows: list[list[torch.Tensor]]) -> list[torch.Tensor]:
    """Brains' tensor lists, parameter by parameter: the order of ``_Stack.rows``."""
    return [t for tensors in zip(*rows, strict=True) for t in tensors]


_FIELDS = ("state", "action", "reward", "next_state", "done", "weight", "steps")


def _targets(stack: _Stack, double: bool) -> torch.Tensor:
    """``qnet.td_targets`` for every brain: (brains, N), fixed for the round."""
    batch = stack.batch
    with torch.no_grad():
        evaluator = stack.target if stack.target is not None else stack.online
        next_q_all = stack.forward(evaluator, batch.next_state)
        if double:
            best = stack.forward(stack.online, batch.next_state).argmax(dim=2, keepdim=True)
            next_q = next_q_all.gather(2, best).squeeze(2)
        else:
            next_q = next_q_all.max(dim=2).values
        discount = stack.gamma**batch.steps
        return batch.reward + discount * next_q * (1.0 - batch.done)


def _loss_gradients(
    stack: _Stack, targets: torch.Tensor, huber: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """``qnet.gradient_step``'s weighted loss per brain (brains,) and its errors
    Q(s, a) - y (brains, N); each brain's gradient goes to ``stack.grad``."""
    batch = stack.batch
    with torch.no_grad():
        losses, errors, grads = handgrad.loss_gradients(
            stack.layers,
            stack.views(stack.online),
            batch.state,
            batch.action,
            targets,
            batch.weight,
            huber,
        )
        stack.grad = torch.cat([g.flatten(1) for g in grads], dim=1)
    return losses, errors


def _adam_step(stack: _Stack, group: dict) -> None:
    """Clip each brain's gradient to its GradClip norm as ``clip_grad_norm_`` does, then the
    learners' own Adam (``torch.optim.adam.adam``, the function their ``step`` calls, with
    their settings ``group``) on the stacked parameters and the learners' own moments and
    step counts: one call per learning rate in the group."""
    grad = stack.grad
    norms = torch.stack([g.flatten(1).norm(dim=1) for g in stack.views(grad)], dim=1)
    total = norms.norm(dim=1, keepdim=True)  # clip_grad_norm_'s norm of the norms
    grad.mul_((stack.max_norm / (total + _CLIP_EPSILON)).clamp(max=1.0))
    exp_avgs, exp_avg_sqs, steps = stack.adam_tensors()
    with torch.no_grad():
        params, grads = stack.rows(stack.online.detach()), stack.rows(grad)
    lrs = [learner.optimizer.param_groups[0]["lr"] for learner in stack.learners]
    for lr in set(lrs):
        mine = [j for j in range(len(params)) if lrs[j % len(stack)] == lr]
        every = len(mine) == len(params)
        settings = {
            "foreach": group["foreach"],
            "fused": group["fused"],
            "capturable": group["capturable"],
            "differentiable": group["differentiable"],
            "decoupled_weight_decay": group.get("decoupled_weight_decay", False),
            "amsgrad": group["amsgrad"],
            "beta1": group["betas"][0],
            "beta2": group["betas"][1],
            "lr": lr,
            "weight_decay": group["weight_decay"],
            "eps": group["eps"],
            "maximize": group["maximize"],
        }
        adam_update(
            *(ts if every else [ts[j] for j in mine] for ts in (params, grads, exp_avgs)),
            exp_avg_sqs if every else [exp_avg_sqs[j] for j in mine],
            [],
            steps if every else [steps[j] for j in mine],
            # The keywords this torch takes (decoupled_weight_decay came in 2.7, say).
            **{key: value for key, value in settings.items() if key in qnet.ADAM_KEYWORDS},
        )
    stack.grad = None


def _finite(stack: _Stack) -> list[bool]:
    """``qnet.is_finite`` per brain: every parameter's norm finite."""
    with torch.no_grad():
        norms = torch.stack([p.flatten(1).norm(dim=1) for p in stack.views(stack.online)], dim=1)
        return torch.isfinite(norms).all(dim=1).tolist()


def _update_targets(stack: _Stack, epochs: int) -> None:
    """``Learner.target_rule`` per brain, after its round was counted: hard copies where
    due, Polyak for the others, each as one operation on the stack."""
    if stack.target is None:
        return
    rules = [learner.target_rule(epochs) for learner in stack.learners]
    with torch.no_grad():
        if any(tau > 0 for _, tau in rules):
            tau = stack.column([tau for _, tau in rules])
            stack.target.mul_(1.0 - tau).addcmul_(stack.online.detach(), tau)
        if any(copy for copy, _ in rules):
            rows = torch.tensor([i for i, (copy, _) in enumerate(rules) if copy])
            stack.target[rows] = stack.online.detach()[rows]


def _solo(learner: Learner, round_: Round) -> RoundOutcome | Exception:
    """The rest of a round on the learner's own path: where a batched loss or the weights were
    not finite, the solo code raises (and restores) exactly as ``train_round`` would."""
    try:
        while not round_.finished:
            learner.step_round(round_)
        return learner.finish_round(round_)
    except (qnet.TrainingDiverged, WeightsDiverged) as failure:
        return failure


def _start(learner: Learner, batches: int) -> Round | None:
    """``Learner.sample_round``, with the n-step counts that a group's targets take."""
    round_ = learner.sample_round(batches)
    if round_ is not None and round_.batch.steps is None:
        round_.batch = round_.batch._replace(steps=torch.ones_like(round_.batch.reward))
    return round_


def train_together(
    learners: Sequence[Learner], batches: int = 1
) -> list[RoundOutcome | Exception | None]:
    """Every learner's ``train_round()`` as one batched computation (with ``batches``: its
    round of ``start_round(batches)``, a sample of batches x BatchSize): per learner its
    RoundOutcome (``seconds``: the group's time split evenly), None where its buffer holds
    fewer than a batch, or the TrainingDiverged / WeightsDiverged its solo round would have
    raised (it is left as the solo round leaves it; the others go on). ValueError if the
    learners do not share one ``group_key``."""
    keys = {group_key(learner) for learner in learners}
    if len(keys) > 1 or None in keys:
        raise ValueError(
            "train_together takes learners of one group_key (same network, Epochs, BatchSize, "
            f"loss, target and Double DQN; no image or noisy brains): got {len(keys)} keys"
        )
    started = time.perf_counter()
    results: list[RoundOutcome | Exception | None] = [None] * len(learners)
    rounds = {
        i: r for i, learner in enumerate(learners) if (r := _start(learner, batches)) is not None
    }
    if rounds:
        _train(learners, rounds, results)
    share = (time.perf_counter() - started) / max(1, len(learners))
    return [r._replace(seconds=share) if isinstance(r, RoundOutcome) else r for r in results]


def _train(learners: Sequence[Learner], rounds: dict[int, Round], results: list) -> None:
    first = learners[next(iter(rounds))]
    hp, adam = first.hp, first.optimizer.param_groups[0]
    huber, double = hp.loss_function == "huber", hp.double_dqn and first.target_net is not None
    members = list(rounds)
    stack = _Stack([learners[i] for i in members], [rounds[i] for i in members])
    targets = _targets(stack, double)
    for i, row in zip(members, targets, strict=True):
        rounds[i].targets = row
    epoch = 0
    while epoch < hp.epochs and members:
        losses, errors = _loss_gradients(stack, targets, huber)
        values = losses.tolist()
        finite_losses = [math.isfinite(v) for v in values]
        if not all(finite_losses):
            members, stack, targets = _peel(stack, members, rounds, finite_losses, results)
            continue  # the same epoch again for the brains that go on
        if epoch == 0:
            for i, row in zip(members, errors.cpu().numpy(), strict=True):
                rounds[i].td_error = row
        for i, value in zip(members, values, strict=True):
            rounds[i].losses.append(value)
        _adam_step(stack, adam)
        epoch += 1
    if not members:
        return
    finite = _finite(stack)
    if not all(finite):
        members, stack, _ = _peel(stack, members, rounds, finite, results)
        if not members:
            return
    _finish(stack, members, rounds, results)


def _peel(
    stack: _Stack, members: list[int], rounds: dict[int, Round], ok: list[bool], results: list
) -> tuple[list[int], _Stack, torch.Tensor | None]:
    """Hand the brains whose ``ok`` is false (a loss or weights not finite) to the solo path
    from where they are, and stack the others again."""
    stack.scatter()
    keep = [i for i, good in zip(members, ok, strict=True) if good]
    for i in members:
        if i not in keep:
            results[i] = _solo(stack.learners[members.index(i)], rounds[i])
    if not keep:
        return [], stack, None
    learners = [stack.learners[members.index(i)] for i in keep]
    survivors = _Stack(learners, [rounds[i] for i in keep])
    return keep, survivors, torch.stack([rounds[i].targets for i in keep])


def _finish(stack: _Stack, members: list[int], rounds: dict[int, Round], results: list) -> None:
    """``Learner.finish_round`` for brains whose weights are finite: rounds, priorities, the
    target network, then the stack back into each learner."""
    for i, learner in zip(members, stack.learners, strict=True):
        results[i] = learner.count_round(rounds[i])
    _update_targets(stack, len(rounds[members[0]].losses))
    stack.scatter()
