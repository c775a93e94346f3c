"""The SRL learners' training step: the probes are instruments, and CSRL's look-ahead sees the clipped gradient."""

import lightning.pytorch as pl
import pytest
import torch

from vcrl.models import hypernet as hypernet_module
from vcrl.models.learners import GRADIENT_CLIP, SRLLearner
from vcrl.models.srl import srl_loss

FEATURES = 12


def _batches(count: int, size: int = 16, scale: float = 1.0) -> list[dict]:
    """Hand-made batches in the layout of ``encode.TaskData.batches``: the first half of the points
    paired by action with the second half."""
    generator = torch.Generator().manual_seed(1)
    out = []
    for _ in range(count):
        half = size // 2
        a, b = torch.arange(half), torch.arange(half, size)
        out.append(
            {
                "prev_features": scale * torch.randn(size, FEATURES, generator=generator),
                "features": scale * torch.randn(size, FEATURES, generator=generator),
                "prev_prev_action": torch.rand(size, 3, generator=generator) * 2 - 1,
                "prev_action": torch.rand(size, 3, generator=generator) * 2 - 1,
                "reward": torch.rand(size, generator=generator),
                "state": torch.rand(size, 32, generator=generator) * 2 - 1,
                "pairs": {
                    "random": (torch.arange(size), torch.randperm(size, generator=generator)),
                    "same_action": (a, b),
                    "same_action_other_reward": (a[:2], b[:2]),
                },
            }
        )
    return out


def _learner(
    learner: str, task: int, train_probes: bool, state: dict | None = None, probe_steps: int = 1
) -> SRLLearner:
    torch.manual_seed(0)
    learner = SRLLearner(
        FEATURES, ["reaching", "pushing"], learner, seed=0, train_probes=train_probes, probe_steps=probe_steps
    )
    if state is not None:
        learner.load_state_dict(state)
    learner.start_task(task)
    return learner


class _Loader:
    """A re-iterable of batches (a plain list would be taken as several dataloaders)."""

    def __init__(self, batches):
        self.batches = batches

    def __iter__(self):
        return iter(self.batches)

    def __len__(self):
        return len(self.batches)


def _fit(learner: SRLLearner, batches: list[dict]) -> None:
    trainer = pl.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(learner, train_dataloaders=_Loader(batches))


def _encoder_state(learner: SRLLearner) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in learner.state_dict().items() if not k.startswith("probes.")}


@pytest.mark.parametrize("learner, task", [("oracle", 0), ("forgetting", 1), ("csrl", 1)])
def test_training_the_probes_leaves_the_encoder_bitwise_unchanged(learner, task):
    """Large probe gradients (scaled-up states) would shrink the encoder's step under a shared clip."""
    batches = _batches(3)
    for batch in batches:
        batch["state"] = batch["state"] * 1e4  # a probe loss far above the SRL loss
    reference = _learner(learner, task, train_probes=True)
    start = {k: v.clone() for k, v in reference.state_dict().items()}
    with_probes, without = reference, _learner(learner, task, train_probes=False, state=start)
    if learner == "csrl":  # h* of the first task, taken from the same weights
        without.targets = {t: v.clone() for t, v in with_probes.targets.items()}
    _fit(with_probes, batches)
    _fit(without, batches)
    a, b = _encoder_state(with_probes), _encoder_state(without)
    assert any(not torch.equal(a[k], start[k]) for k in a)  # the encoder did learn
    for name in a:
        assert torch.equal(a[name], b[name]), name
    probe = f"probes.{task}.net.0.weight"
    assert not torch.equal(with_probes.state_dict()[probe], start[probe])  # ... and so did the probe
    assert torch.equal(without.state_dict()[probe], start[probe])


def test_the_lookahead_step_comes_from_the_clipped_gradient(monkeypatch):
    """dTheta must be Adam's step on the gradient the optimiser applies: clipped to norm 5 first."""
    seen = []
    original = hypernet_module.adam_candidate_step

    def spy(optimizer, params, into=None):
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        seen.append(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])).item())
        return original(optimizer, params, into)

    monkeypatch.setattr(hypernet_module, "adam_candidate_step", spy)  # CSRL's look-ahead calls it from there
    learner = _learner("csrl", 1, train_probes=True)
    learner.hnet.net[-1].weight.data.mul_(1e3)  # large latents: an SRL gradient far above the clip
    _fit(learner, _batches(2, scale=50.0))
    assert len(seen) == 2
    assert all(norm <= GRADIENT_CLIP * (1 + 1e-4) for norm in seen), seen
    assert max(seen) > 0.5 * GRADIENT_CLIP  # it was clipped, not small to begin with


def test_the_probe_has_its_own_optimiser_without_the_srl_step_decay():
    learner = _learner("oracle", 0, train_probes=True)
    (srl, probe), (scheduler,) = learner.configure_optimizers()
    probe_params = {id(p) for p in learner.probes[0].parameters()}
    assert not probe_params & {id(p) for group in srl.param_groups for p in group["params"]}
    assert probe_params == {id(p) for group in probe.param_groups for p in group["params"]}
    assert scheduler.optimizer is srl


@pytest.mark.parametrize("learner, task", [("oracle", 0), ("csrl", 1)])
def test_more_probe_steps_fit_the_probe_better_and_leave_the_encoder_bitwise_unchanged(learner, task):
    """probe_steps=K: K probe updates per batch on its detached latents; the encoder trains as with one."""
    from torch.nn import functional as F

    batches = _batches(3)
    reference = _learner(learner, task, train_probes=True)
    start = {k: v.clone() for k, v in reference.state_dict().items()}
    many = _learner(learner, task, train_probes=True, state=start, probe_steps=20)
    if learner == "csrl":
        many.targets = {t: v.clone() for t, v in reference.targets.items()}
    _fit(reference, batches)
    _fit(many, batches)
    a, b = _encoder_state(reference), _encoder_state(many)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert many.optimizers()[1].state_dict()["state"][0]["step"] == 3 * 20  # Adam counted every probe update
    assert reference.trainer.global_step == many.trainer.global_step == 3  # ... Lightning's step counts SRL steps

    def probe_error(learner):
        with torch.no_grad():
            latent = learner.encode(batches[-1]["features"], batches[-1]["prev_action"], task)
            return F.l1_loss(learner.probes[task](latent), batches[-1]["state"]).item()

    assert probe_error(many) < 0.95 * probe_error(reference)


def test_csrl_generates_its_encoder_once_a_batch_and_learns_as_from_two_generations(monkeypatch):
    """Both encodings of a batch (s and s') use one generation of the encoder's weights; the loss and the
    hypernetwork's gradient equal those of generating the weights for each encoding."""
    learner = _learner("csrl", 1, train_probes=False)
    batch = _batches(1)[0]
    calls = []
    original = learner.hnet.forward
    monkeypatch.setattr(learner.hnet, "forward", lambda *a, **k: calls.append(a) or original(*a, **k))
    once, *_ = learner.task_loss(batch)
    assert len(calls) == 1
    grads_once = torch.autograd.grad(once, list(learner.hnet.net.parameters()))
    k = learner.current
    s_prev = learner.encode(batch["prev_features"], batch["prev_prev_action"], k)  # generated here ...
    s = learner.encode(batch["features"], batch["prev_action"], k)  # ... and again here
    action = learner.normalise_action(k, batch["prev_action"])
    reward = (batch["reward"] - getattr(learner, f"reward_mean_{k}")) / getattr(learner, f"reward_scale_{k}")
    twice, _ = srl_loss(s_prev, s, action, reward, learner.inverse[k], learner.reward_models[k], batch["pairs"])
    assert len(calls) == 3
    torch.testing.assert_close(once, twice, rtol=0, atol=0)
    for a, b in zip(grads_once, torch.autograd.grad(twice, list(learner.hnet.net.parameters()))):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
