"""Every conf/model and conf/data entry composes and instantiates; the zoo and conf/ agree."""

from pathlib import Path

import hydra
import pytest
import torch

from dg_plugin import registry
from dg_plugin.lit_module import MatcherModule
from tests.conftest import CONF_DIR, SMALL_DATA, pretrained_descriptor_overrides

MODEL_CONFIGS = sorted(p.stem for p in (CONF_DIR / "model").glob("*.yaml"))
DATA_CONFIGS = sorted(p.stem for p in (CONF_DIR / "data").glob("*.yaml"))


def test_every_registered_name_has_a_config():
    # A preset ("lightglue-disk") is its matcher with the authors' weights: the matcher's config.
    matchers = {registry.resolve_matcher(name)[0] for name in registry.list_matchers()}
    assert matchers <= set(MODEL_CONFIGS)
    assert set(registry.list_datamodules()) <= set(DATA_CONFIGS)


@pytest.mark.parametrize("name", MODEL_CONFIGS)
def test_model_config_instantiates_the_registered_matcher(compose_cfg, name):
    cfg = compose_cfg([f"model={name}"] + (pretrained_descriptor_overrides(name) or []))
    module = hydra.utils.instantiate(cfg.model)
    assert isinstance(module, MatcherModule)
    assert isinstance(module.matcher, registry.get_matcher_class(cfg.model.matcher))
    for key, value in cfg.model.matcher_conf.items():
        assert module.hparams.matcher_conf[key] == value


def test_ablation_configs_switch_one_key(compose_cfg):
    base = compose_cfg(["model=dynamicglue"]).model.matcher_conf
    for name, key, value in [("no_edge_features", "edge_features", False),
                             ("no_time", "use_time", False), ("no_pair_norm", "pair_norm", False),
                             ("iterative", "iterative", True)]:
        conf = compose_cfg([f"model=dynamicglue_{name}"]).model.matcher_conf
        assert conf[key] == value
        assert {k: v for k, v in conf.items() if k != key} == \
            {k: v for k, v in base.items() if k != key}


# Real datasets need data.root (an existing folder; sequences are only read in prepare_data).
NEEDS_ROOT = {"folder", "hilti", "tum4seasons", "waymo"}


@pytest.mark.parametrize("name", DATA_CONFIGS)
def test_data_config_instantiates(compose_cfg, name, tmp_path):
    cfg = compose_cfg([f"data={name}"] + (SMALL_DATA if name == "points" else []) +
                      ([f"data.root={tmp_path}"] if name in NEEDS_ROOT else []))
    datamodule = hydra.utils.instantiate(cfg.data)
    if name in registry.list_datamodules():
        assert isinstance(datamodule, registry.get_datamodule_class(name))


@pytest.mark.parametrize("group", ["trainer", "logger", "callbacks", "debug", "experiment"])
def test_every_option_of_the_group_composes(compose_cfg, group):
    for path in sorted((CONF_DIR / group).glob("*.yaml")):
        cfg = compose_cfg([f"{group}={path.stem}"])
        assert cfg is not None


def test_wandb_logger_is_offline_without_api_key(compose_cfg, monkeypatch, tmp_path: Path):
    from dg_plugin.runs import register_resolvers

    register_resolvers()
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    cfg = compose_cfg(["logger=wandb"])
    assert cfg.logger.wandb.offline is True
    monkeypatch.setenv("WANDB_API_KEY", "x" * 40)
    assert cfg.logger.wandb.offline is False


def test_model_overrides_give_each_swept_model_its_own_size(compose_cfg):
    from dg_plugin.runs import apply_model_overrides

    cfg = apply_model_overrides(compose_cfg(["experiment=zoo_street_small",
                                             "model=dynamicglue_no_time"]))
    # The dynamicglue entry covers the ablation; the ablation's own switch stays.
    assert cfg.model.matcher_conf.descriptor_dim == 64 and cfg.model.matcher_conf.n_layers == 3
    assert cfg.model.matcher_conf.use_time is False
    assert cfg.model.matcher_conf.input_dim == 128  # follows data.descriptor_dim (SIFT)
    assert cfg.model.optimizer.lr == 1e-3
    lightglue = apply_model_overrides(compose_cfg(["experiment=zoo_street_small",
                                                   "model=lightglue"]))
    assert lightglue.model.matcher_conf.num_heads == 2
    mnn = compose_cfg(["experiment=zoo_street_small", "model=mnn"])
    assert apply_model_overrides(mnn) is mnn  # no entry: unchanged


def test_small_distillation_stages_change_what_they_say(compose_cfg):
    """The three stages of train_release.py --recipe lg-small-dense: LighterGlue's transformer
    with a new DISK input projection and a teacher throughout; stage 2 dense self attention and
    a photograph batch after every street batch; stage 3 photographs at 2048 keypoints while
    the streets stay at 512 (the two inner datamodules keep their own features). The fourth
    experiment after them (docs/profile.md): a 2048-keypoint photograph batch after every
    street batch from twice the pairs, with a learning rate that a cosine takes from 1e-4 to
    zero over the stage's steps."""
    sparse, dense, dense2048, photos2048 = (
        compose_cfg([f"experiment={name}"]) for name in
        ("distill_lg_small_street_mixed", "distill_lg_small_dense_street_mixed",
         "distill_lg_small_dense2048_street_mixed", "distill_lg_small_photos2048_street_mixed"))
    for cfg in (sparse, dense, dense2048, photos2048):
        conf = cfg.model.matcher_conf
        assert (conf.weights, conf.new_input_projection, conf.cross_graph) == ("xfeat", True, "once")
        assert cfg.model.teacher == "dynamicglue-lg-disk" and cfg.data.descriptor_dim == 128
        assert cfg.data.primary.features.max_keypoints == 512
    assert sparse.model.matcher_conf.self_graph == "knn_anchors"
    assert dense.model.matcher_conf.self_graph == dense2048.model.matcher_conf.self_graph == "dense"
    assert (sparse.data.secondary_every, dense.data.secondary_every,
            dense2048.data.secondary_every) == (4, 1, 2)
    assert sparse.data.secondary.features.max_keypoints == 512
    assert dense.data.secondary.features.max_keypoints == 512
    assert dense2048.data.secondary.features.max_keypoints == 2048
    assert dense2048.data.secondary.features.name == "disk"
    assert dense2048.hydra.run.dir.endswith("lg_small_dense2048_distill")
    assert photos2048.model.matcher_conf.self_graph == "dense"
    assert photos2048.data.secondary_every == 1
    assert photos2048.data.secondary.features.max_keypoints == 2048
    assert photos2048.data.secondary.num_train_pairs == 2 * dense2048.data.secondary.num_train_pairs
    assert photos2048.hydra.run.dir.endswith("lg_small_photos2048_distill")
    # The schedule, stepped per optimiser step as the LightningModule configures it.
    assert photos2048.model.scheduler_interval == "step"
    steps = photos2048.trainer.max_steps
    optimizer = hydra.utils.instantiate(photos2048.model.optimizer)([torch.zeros(1, requires_grad=True)])
    scheduler = hydra.utils.instantiate(photos2048.model.scheduler)(optimizer)
    lrs = []
    for _ in range(steps):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == pytest.approx(1e-4)
    assert lrs[steps // 2] == pytest.approx(0.5e-4, rel=1e-6)  # cos(pi / 2) = 0: half way
    assert lrs[-1] < 1e-8 and all(a >= b for a, b in zip(lrs, lrs[1:]))


def test_xfeat_distillation_recipe_refuses_moving_with_the_authors_teacher(compose_cfg):
    """The XFeat candidate: the authors' LighterGlue as both the start and the teacher, the
    street's moving keypoints sent to the teacher's dustbin, XFeat at 512 keypoints on the
    streets and at 2048 on the photographs, the cross graph once and dense self attention."""
    cfg = compose_cfg(["experiment=distill_xfeat_street_mixed"])
    conf = cfg.model.matcher_conf
    assert (conf.weights, conf.self_graph, conf.cross_graph) == ("xfeat", "dense", "once")
    assert conf.depth_confidence == 0.95
    assert cfg.model.teacher == "lighterglue-xfeat" and cfg.model.teacher_refuses_moving
    assert cfg.data.primary.features.name == cfg.data.secondary.features.name == "xfeat"
    assert cfg.data.primary.features.max_keypoints == 512
    assert cfg.data.secondary.features.max_keypoints == 2048
    assert cfg.data.primary.train_moving == "gt" and cfg.data.descriptor_dim == 64
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps
    assert cfg.hydra.run.dir.endswith("xfeat/distill")
    # stage 2: the street batches from their labels alone, half the learning rate
    labels = compose_cfg(["experiment=distill_xfeat_street_labels"])
    assert labels.model.distill_moving_batches is False
    assert labels.model.optimizer.lr == cfg.model.optimizer.lr / 2
    assert labels.model.teacher == cfg.model.teacher and labels.model.teacher_refuses_moving
    assert labels.hydra.run.dir.endswith("xfeat/distill_street_labels")
    # the sparse self graph variant: nothing else changes but the schedule's length
    sparse = compose_cfg(["experiment=distill_xfeat_sparse_street_mixed"])
    assert sparse.model.matcher_conf.self_graph == "knn_anchors"
    assert sparse.model.matcher_conf.cross_graph == "once"
    assert sparse.model.scheduler.T_max == sparse.trainer.max_steps == 300
    assert sparse.data.secondary.features.max_keypoints == 2048
    assert sparse.hydra.run.dir.endswith("xfeat/distill_sparse")


def test_xfeat_dense_recipes_learn_from_labels_and_distill_only_photographs(compose_cfg):
    """The XFeat recipes on the DISK v2 pattern: the authors' LighterGlue as the start, dense
    self attention, the cross graph once, no teacher; the variant adds LighterGlue as the
    teacher of the photograph batches alone and weighs the moving keypoints 3x, not 10x."""
    dense = compose_cfg(["experiment=release_xfeat_dense_street_mixed"])
    conf = dense.model.matcher_conf
    assert (conf.weights, conf.self_graph, conf.cross_graph) == ("xfeat", "dense", "once")
    assert conf.depth_confidence == conf.width_confidence == 0.95
    assert conf.moving_loss_weight == 10.0
    assert dense.model.get("teacher") is None
    assert dense.data.secondary_every == 3 and dense.data.secondary.num_train_pairs == 540
    assert dense.data.primary.features.max_keypoints == 512
    assert dense.data.secondary.features.max_keypoints == 2048
    assert dense.trainer.max_steps == 700
    assert dense.hydra.run.dir.endswith("xfeat/street_mixed_dense_self")
    photo = compose_cfg(["experiment=release_xfeat_dense_photo_distill"])
    assert photo.model.teacher == "lighterglue-xfeat"
    assert photo.model.distill_moving_batches is False
    assert photo.model.matcher_conf.moving_loss_weight == 3.0
    for key in ("weights", "self_graph", "cross_graph", "depth_confidence"):
        assert photo.model.matcher_conf[key] == conf[key]
    assert photo.data.secondary.features.max_keypoints == 2048
    assert photo.trainer.max_steps == dense.trainer.max_steps
    assert photo.hydra.run.dir.endswith("xfeat/dense_photo_distill")
    # the cosine variant: half the learning rate, decayed to zero over the same 700 steps
    cosine = compose_cfg(["experiment=release_xfeat_dense_cosine"])
    assert cosine.model.optimizer.lr == dense.model.optimizer.lr / 2
    assert cosine.model.scheduler.T_max == cosine.trainer.max_steps == 700
    assert cosine.model.get("teacher") is None
    assert cosine.model.matcher_conf.moving_loss_weight == conf.moving_loss_weight
    assert cosine.hydra.run.dir.endswith("xfeat/dense_cosine")
    # half the batches photographs: one epoch of 280 + 280 batches, the cosine over it
    half = compose_cfg(["experiment=release_xfeat_dense_photos_half"])
    assert half.data.secondary_every == 1
    assert half.model.scheduler.T_max == half.trainer.max_steps == 560
    assert half.model.optimizer.lr == cosine.model.optimizer.lr
    assert half.hydra.run.dir.endswith("xfeat/dense_photos_half")
    # no photograph batches: the street scenes alone, with the mixed recipe's street settings
    street = compose_cfg(["experiment=release_xfeat_dense_street_only"])
    assert street.data._target_.endswith("StreetDataModule")
    for key in ("num_train_sequences", "num_val_sequences", "train_moving", "batch_size"):
        assert street.data[key] == dense.data.primary[key]
    assert street.data.moving.epipolar_px == dense.data.primary.moving.epipolar_px
    for key in ("weights", "self_graph", "cross_graph", "depth_confidence", "width_confidence",
                "moving_loss_weight"):
        assert street.model.matcher_conf[key] == conf[key]
    assert street.data.features.name == "xfeat" and street.data.features.max_keypoints == 512
    assert street.hydra.run.dir.endswith("xfeat/dense_street_only")
    # the transformer frozen: the patterns name LighterGlue's layers and input, not its heads
    heads = compose_cfg(["experiment=release_xfeat_dense_heads"])
    assert list(heads.model.freeze) == ["input_projection.*", "positional_encoding.*", "layers.*"]
    assert heads.model.optimizer.lr == 5 * dense.model.optimizer.lr
    assert heads.hydra.run.dir.endswith("xfeat/dense_heads")
    # the photographs labelled as tightly as the metric scores them; the streets unchanged
    tight = compose_cfg(["experiment=release_xfeat_dense_tight"])
    assert tight.data.secondary.match_px == tight.data.secondary.unmatchable_px == 3.0
    assert dense.data.secondary.unmatchable_px == 5.0
    assert tight.data.primary.unmatchable_px == dense.data.primary.unmatchable_px
    assert tight.model.get("freeze") is None and tight.trainer.max_steps == 700
    assert tight.hydra.run.dir.endswith("xfeat/dense_tight")


def test_freeze_patterns_reach_the_module(compose_cfg):
    """``model.freeze`` from the config freezes exactly the matcher parameters it names."""
    from hydra.utils import instantiate

    cfg = compose_cfg(["model=dynamicglue_lg", "features=xfeat", "data=street",
                       "model.matcher_conf.weights=xfeat", "model.freeze=[layers.*]"])
    module = instantiate(cfg.model)
    frozen = {n for n, p in module.matcher.named_parameters() if not p.requires_grad}
    assert frozen == {n for n, _ in module.matcher.named_parameters() if n.startswith("layers.")}
