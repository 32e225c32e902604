"""Network pieces of the stacked agents, every member at once (agents/networks.py and
agents/mixture.py are the single run's): inputs [S, B, ...], parameters ``StackedParameters``
named as the members' modules name them, each piece under its module's prefix."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch.nn import functional as F

from agents.fast.layer_backward import relu_backward
from agents.mixture import GaussianMixture, MixturePolicyHead
from agents.picnn_network import PICNNHead, negative_entropy
from agents.replay import Batch
from agents.stacked.adam import StackedAdam
from agents.stacked.parameters import StackedParameters, linear
from agents.torch_internals import foreach_lerp_

HOST = torch.device("cpu")   # where the members' generators draw (agents/stacked/base.py)


def state_features(p: StackedParameters, prefix: str, obs: torch.Tensor) -> torch.Tensor:
    """A ``StateLayer``: state -> FC 200 -> ReLU."""
    return F.relu(linear(obs, p, prefix + ".fc"), inplace=True)


def late_fusion_q(p: StackedParameters, prefix: str, features: torch.Tensor, action_dim: int
                  ) -> "LateFusionValues":
    """A ``LateFusionQ`` at states with features [S, B, F], as a function of actions [S, B, D] or
    [S, B, N, D], giving [S, B] or [S, B, N]."""
    return LateFusionValues(p, prefix, features, action_dim)


class LateFusionValues:
    """Q of every member's late-fusion head at fixed states, as a function of the actions
    (``agents.networks.ActionValues`` for a stack): the fused layer's state part W_s f + b is
    computed once and broadcast over the N actions of each state. ``action_gradient`` gives dQ/da
    without building a graph, as autograd computes it (the gradient ascent's fast path)."""

    def __init__(self, p: StackedParameters, prefix: str, features: torch.Tensor, action_dim: int):
        self.p, self.prefix, self.action_dim = p, prefix, action_dim
        w_state, self.w_action = p[prefix + ".fuse.weight"].split([features.shape[-1], action_dim], dim=1)
        self.state_part = torch.baddbmm(p[prefix + ".fuse.bias"], features, w_state)    # [S, B, 200]

    def pre_activation(self, actions: torch.Tensor, in_place: bool = False) -> torch.Tensor:
        """W_s f + b + W_a a for actions [S, B, (N,) D], [S, B, (N,) 200]; ``in_place``: summed
        into the action part's own memory."""
        members = actions.shape[0]
        rows = actions.reshape(members, -1, self.action_dim)
        # One action dimension: an outer product, a third of a batched product's time.
        action_part = rows * self.w_action if self.action_dim == 1 else torch.bmm(rows, self.w_action)
        per_state = self.state_part.unsqueeze(-2) if actions.dim() == 4 else self.state_part
        hidden = action_part.view(*actions.shape[:-1], -1)
        return hidden.add_(per_state) if in_place else hidden + per_state

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        members = actions.shape[0]
        # Without a graph (a ranking of sampled actions: [S, B, N, 200] activations), the fused
        # layer is summed, rectified and weighed in the action part's own memory: the same
        # numbers in half the time. With one, autograd needs each intermediate as it was.
        in_place = not torch.is_grad_enabled()
        hidden = F.relu(self.pre_activation(actions, in_place), inplace=in_place)
        values = linear(hidden.view(members, -1, hidden.shape[-1]), self.p, self.prefix + ".out",
                        overwrite=in_place)
        return values.view(actions.shape[:-1])

    @torch.no_grad()
    def action_gradient(self, actions: torch.Tensor) -> torch.Tensor:
        """d(sum of Q)/da for every action, shaped as ``actions``: autograd's operations for
        ``self(actions).sum()`` in its order, so its numbers bit for bit. The output layer's
        backward passes its weight row to every row; the ReLU's passes it where the fused layer
        is positive; the fused layer's maps it back through W_a."""
        members = actions.shape[0]
        pre = self.pre_activation(actions).view(members, -1, self.w_action.shape[-1])   # [S, R, 200]
        out_row = self.p[self.prefix + ".out.weight"].transpose(1, 2).expand_as(pre)
        passed = relu_backward(out_row, pre)
        if self.action_dim == 1:   # the outer product's backward: a sum along each row
            grad = (passed * self.w_action).sum(-1, keepdim=True)
        else:
            grad = passed.bmm(self.w_action.transpose(1, 2))
        return grad.view(actions.shape)


def picnn_q(p: StackedParameters, prefix: str, obs: torch.Tensor, features: torch.Tensor,
            head: PICNNHead) -> Callable[[torch.Tensor], torch.Tensor]:
    """A ``PICNNHead`` at states [S, B, obs_dim] with features [S, B, F], as a function of actions
    [S, B, D] or [S, B, N, D], giving [S, B] or [S, B, N]: -(f(s, a) + the negative entropy of a's
    place in the box); ``head``: any member's head, for the box."""
    convex = picnn_convex_part(p, prefix, obs, features)
    return lambda actions: -(convex(actions) + negative_entropy(head.to_unit(actions)))


def picnn_convex_part(p: StackedParameters, prefix: str, obs: torch.Tensor, features: torch.Tensor
                      ) -> Callable[[torch.Tensor], torch.Tensor]:
    """``PICNNHead.convex_part`` f(s, a) at states [S, B, obs_dim] with features [S, B, F], as a
    function of the actions; each layer's state terms are computed once and broadcast over the N
    actions of a state."""
    def layer(name: str, x: torch.Tensor) -> torch.Tensor:
        return linear(x, p, f"{prefix}.{name}")

    u2 = layer("u2", features)
    y0_gate, u0 = layer("y0_gate", obs), layer("u0", obs)
    z1_gate, y1_gate = F.relu(layer("z1_gate", features), inplace=True), layer("y1_gate", features)
    u1 = layer("u1", features)
    z2_gate = F.relu(layer("z2_gate", u2), inplace=True)
    y2_gate, u2_out = layer("y2_gate", u2), layer("u2_out", u2)

    def convex(actions: torch.Tensor) -> torch.Tensor:
        def per_action(t: torch.Tensor) -> torch.Tensor:
            return t.unsqueeze(-2) if actions.dim() == obs.dim() + 1 else t
        z1 = F.relu(layer("y0", actions * per_action(y0_gate)) + per_action(u0), inplace=True)
        z2 = F.relu(layer("z1", z1 * per_action(z1_gate)) + layer("y1", actions * per_action(y1_gate))
                    + per_action(u1), inplace=True)
        f = (layer("z2", z2 * per_action(z2_gate)) + layer("y2", actions * per_action(y2_gate))
             + per_action(u2_out))
        return f.squeeze(-1)
    return convex


def project_picnn(p: StackedParameters, prefix: str) -> None:
    """``PICNNHead.project`` for every member: the weights that must stay non-negative clipped to 0."""
    with torch.no_grad():
        for name in ("z1", "z2"):
            p[f"{prefix}.{name}.weight"].clamp_(min=0.0)


def mixture_outputs(p: StackedParameters, prefix: str, features: torch.Tensor) -> torch.Tensor:
    """A ``MixturePolicyHead``'s hidden and output layers: the tanh outputs [S, B, 2KD + K]."""
    return torch.tanh(linear(F.relu(linear(features, p, prefix + ".fc"), inplace=True), p, prefix + ".out"))


def greedy(head: MixturePolicyHead, outputs: torch.Tensor) -> torch.Tensor:
    """The mean of each state's heaviest component, [S, B, D], from the tanh outputs of ``head``
    (any member's head: it only reads the outputs' layout and the box)."""
    raw_means, _, logits = outputs.split(head.split_sizes, dim=-1)
    heaviest = logits.argmax(dim=-1)[..., None, None].expand(-1, -1, 1, head.d)
    return head.to_box(head.per_component(raw_means).gather(2, heaviest).squeeze(2))


def member_draws(draw: Callable[..., torch.Tensor], generators: Sequence[torch.Generator],
                 *shape: int, device: torch.device = HOST) -> torch.Tensor:
    """``draw(shape, generator=g)`` (``torch.rand``, ``torch.randn``) for every member from its own
    generator, stacked: [S, *shape] on ``device``. Each generator draws on the host, as its single
    run draws, whatever the stack's device."""
    return torch.stack([draw(shape, generator=g, device=HOST) for g in generators]).to(device)


def bootstrapped_values(batch: Batch, generators: Sequence[torch.Generator], discarded: torch.Generator,
                        value_of: Callable[[torch.Tensor, Sequence[torch.Generator]], torch.Tensor]
                        ) -> torch.Tensor:
    """``value_of(next states, generators)`` [S, B] where a transition bootstraps, else 0, for a
    value that draws random numbers (a search for the maximising action). It is computed for every
    member's whole batch whenever one of its transitions bootstraps, and not at all when none of
    any member's does; a member none of whose transitions bootstrap draws from ``discarded``
    instead of its own generator, so what each member draws depends on its own batch alone."""
    live = batch.not_done > 0
    searching = live.any(dim=1).tolist()
    if not any(searching):
        return torch.zeros_like(batch.rewards)
    values = value_of(batch.next_obs, [g if s else discarded for g, s in zip(generators, searching)])
    return torch.where(live, values, torch.zeros_like(values))


def sample(policy: GaussianMixture, n: int, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """n actions per state from every member's mixture (weights [S, B, K]), [S, B, n, D], clipped
    to the box. Each member draws its components, then its noise, from its own generator, as
    ``GaussianMixture.sample`` draws them from torch's. A diverged member's weights (not finite)
    are drawn from as if equal: its slot is still computed and ignored, and ``torch.multinomial``
    would refuse them and stop the whole group."""
    device = policy.means.device
    weights = torch.where(policy.weights.isfinite(), policy.weights, 1.0).to(HOST)
    components = torch.stack([torch.multinomial(member, n, replacement=True, generator=g)
                              for member, g in zip(weights, generators)]).to(device)
    batch, dim = policy.weights.shape[1], policy.means.shape[-1]
    noise = member_draws(torch.randn, generators, batch, n, dim, device=device)
    index = components.unsqueeze(-1).expand(-1, -1, -1, dim)
    means, stds = policy.means.gather(2, index), policy.stds.gather(2, index)
    return torch.clamp(means + stds * noise, policy.low, policy.high)


def member_means(values: torch.Tensor) -> torch.Tensor:
    """Each member's mean over all of its elements, in float64, as a diagnostic is recorded."""
    return values.detach().flatten(1).mean(dim=1, dtype=torch.float64)


def q_regression_step(q: torch.Tensor, target: torch.Tensor, optimizer: StackedAdam,
                      online: StackedParameters, target_net: StackedParameters, tau: float, record: bool,
                      after_step: Callable[[], None] | None = None
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The update of an agent that learns Q alone: one step of every member's squared error of
    ``q`` [S, B] toward ``target`` (each member's own mean), ``after_step`` (a projection, say),
    then the soft update of ``target_net``. Each member's loss [S] and, when ``record``, its
    diagnostics (name -> [S])."""
    losses = (q - target).pow(2).mean(dim=1)
    optimizer.descend(losses)
    if after_step is not None:
        after_step()
    foreach_lerp_(target_net.all(), online.all(), tau)
    noted = {"q_loss": losses.detach(), "q_mean": member_means(q)} if record else {}
    return losses.detach(), noted
