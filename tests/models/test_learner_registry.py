"""The SRL learner registry: every learner is one file under vcrl/learners/ that the Lightning module, vcrl encode's
command line, its checkpoints and the dry run pick up; each learner through a task into the next, and back from its
checkpoint."""

import dataclasses

import pytest
import torch
from click.testing import CliRunner

from tests.models.test_learners import FEATURES, _batches, _Loader
from vcrl.checkpoints import RunError
from vcrl.learners import LEARNERS, Learner, learner_class, learner_groups, learner_names, option, register_learner
from vcrl.models.learners import SRLLearner


def test_the_learners_are_registered_in_the_thesiss_order_each_option_with_its_source_and_flag():
    assert learner_names() == ["oracle", "forgetting", "csrl", "ewc", "si", "replay", "multitask"]
    assert learner_groups()["study"] == ["oracle", "forgetting", "csrl"]
    assert learner_groups()["baselines"] == ["ewc", "si", "replay", "multitask"]
    from vcrl.cli import encode

    help_text = " ".join(CliRunner().invoke(encode, ["--help"]).output.split())
    flags = []
    for name in learner_names():
        assert learner_class(name).summary in help_text
        for f in dataclasses.fields(learner_class(name).Options):
            assert f.metadata["source"] and LEARNERS.option_flag(name, f) in help_text
            flags.append(LEARNERS.option_flag(name, f))
    assert flags == ["--csrl-beta", "--ewc-lambda", "--ewc-gamma", "--si-c", "--si-damping", "--replay-points"]


def test_a_learner_class_that_breaks_the_contract_is_refused_when_it_is_defined():
    with pytest.raises(TypeError, match="lacks a summary"):

        @register_learner
        class NoSummary(Learner):
            name = "no_summary"

    with pytest.raises(TypeError, match="its default must be above 0"):

        @register_learner
        class Zero(Learner):
            name = "zero"
            summary = "a damping out of its own bounds"

            @dataclasses.dataclass(frozen=True)
            class Options:
                damping: float = option(0.0, "a damping.", "nowhere", above=0)

    assert "zero" not in learner_names() and "no_summary" not in learner_names()


def test_an_option_of_a_learner_not_chosen_is_a_one_line_error():
    with pytest.raises(
        RunError, match="--si-c is an option of --learner si, not of --learner oracle or --learner csrl"
    ):
        LEARNERS.options_from_flags(["oracle", "csrl"], {"si_c": 2.0, "ewc_lambda_": None})
    assert LEARNERS.options_from_flags(["si"], {"si_c": 2.0})["si"] == {"c": 2.0, "damping": 1e-3}


def test_a_checkpoint_written_before_learners_had_options_reads_its_hyperparameters_as_them():
    """vcrl 0.2.0's checkpoints kept ``ewc_lambda``, ``si_c``, ``beta``, ... as the module's own hyperparameters."""
    old = SRLLearner(FEATURES, ["reaching", "pushing"], "ewc", ewc_lambda=4.0, ewc_gamma=0.5, si_c=3.0, beta=1.0)
    assert old.method.options == learner_class("ewc").Options(lambda_=4.0, gamma=0.5)
    assert old.hparams["options"] == {"lambda_": 4.0, "gamma": 0.5} and "ewc_lambda" not in old.hparams
    assert SRLLearner(FEATURES, ["reaching"], "csrl", beta=0.25).method.options.beta == 0.25


@pytest.mark.parametrize("name", learner_names())
def test_every_learner_trains_into_its_second_task_and_comes_back_from_its_checkpoint_the_same(name, tmp_path):
    """A task of training, its consolidation, a step of the next task (with the earlier position's points where
    the learner rehearses): the checkpoint reloads the same weights, state and options, and the reloaded learner
    encodes both positions as the trained one does."""
    import lightning.pytorch as pl

    def fit(batches):
        trainer = pl.Trainer(
            max_epochs=1,
            accelerator="cpu",
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
        )
        trainer.fit(learner, train_dataloaders=_Loader(batches))
        return trainer

    torch.manual_seed(0)
    learner = SRLLearner(FEATURES, ["reaching", "pushing"], name, seed=0, options=LEARNERS.default_options(name))
    learner.start_task(0)
    fit(_batches(2))
    learner.consolidate(_batches(2) if learner.method.wants_batches else None)
    learner.start_task(1)
    later = [
        dict(batch, rehearsal=[dict(_batches(1, size=8)[0], position=0)] if learner.method.rehearses else [])
        for batch in _batches(2)
    ]
    trainer = fit(later)
    path = tmp_path / "learner.ckpt"
    trainer.save_checkpoint(path, weights_only=True)
    again = SRLLearner.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    assert again.name == name and again.current == 1 and again.method.options == learner.method.options
    for key, value in learner.state_dict().items():
        assert torch.equal(value, again.state_dict()[key]), key
    features, actions = torch.randn(5, FEATURES), torch.rand(5, 3)
    learner.eval(), again.eval()
    with torch.no_grad():
        for position in (0, 1):
            assert torch.equal(learner.encode(features, actions, position), again.encode(features, actions, position))
