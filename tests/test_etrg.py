"""ETRG-A: OCID-VLG reading (real layout, synthetic data), its bad inputs, the model, task=rgs."""

import json
import shutil
import warnings

import cv2
import numpy as np
import pytest
import torch
from conftest import compose, tiny_rgs_overrides

from groundgrasp.data.ocid_vlg import VERSIONS, OCIDVLGDataset, collate, read_class_dict
from groundgrasp.data.refer import DatasetError
from groundgrasp.grasp import decode_grasps, jacquard_hit


def test_every_version_and_split_reads(synthetic_ocid_root):
    for version in VERSIONS:
        for split in ("train", "test"):
            ds = OCIDVLGDataset(synthetic_ocid_root, version, split, image_size=128)
            assert len(ds) > 0
    ds = OCIDVLGDataset(synthetic_ocid_root, "multiple", "test", image_size=128)
    item = ds[0]
    assert item["image"].shape == (3, 128, 128) and item["depth"].shape == (1, 128, 128)
    assert item["grasp_maps"].shape == (4, 128, 128) and item["mask"].shape == (1, 128, 128)
    assert item["orig_mask"].shape == (480, 640) and item["grasps"].shape[1] == 5
    d = item["depth"]
    assert 0 <= d.min() and d.max() <= 1 and (d[0, :10] == 1).all()  # letterbox padding rows are 1
    batch = collate([ds[0], ds[1]])
    assert batch["image"].shape[0] == 2 and isinstance(batch["grasps"], list)


def test_class_dictionary_is_read_as_data_not_executed(tmp_path):
    f = tmp_path / "OCID_sub_class_dict.py"
    f.write_text("import numpy as np\nraise SystemExit('executed')\nsubnames = {'apple_1': 1}\n"
                 "colors = {'b': np.array([0.0, 0.0, 1.0]) * 255}\n")
    d = read_class_dict(f)
    assert d["subnames"] == {"apple_1": 1} and "colors" not in d


def test_synthetic_class_dictionary_has_every_name_the_official_readers_import(synthetic_ocid_root):
    """gtziafas/OCID-VLG's dataset.py does `from OCID_sub_class_dict import cnames, subnames,
    instance_to_class` (older revisions and hjy-u/ETRG-RGS: `cnames, colors, subnames, sub_to_class`)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("OCID_sub_class_dict", synthetic_ocid_root / "OCID_sub_class_dict.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # imported, as the official readers do
    for name in ("cnames", "subnames", "sub_to_class", "instance_to_class", "colors"):
        assert isinstance(getattr(module, name), dict), name
    assert module.instance_to_class == module.sub_to_class
    assert set(module.sub_to_class) == set(module.subnames.values())
    for cls in module.sub_to_class.values():  # the visualisers look colours up by class index
        colour = module.colors[str(cls)].tolist()
        assert len(colour) == 3 and all(0 <= c <= 255 for c in colour)
    parsed = read_class_dict(synthetic_ocid_root / "OCID_sub_class_dict.py")  # and ours reads it as data
    assert parsed["instance_to_class"] == module.instance_to_class and "colors" not in parsed


def test_synthetic_novel_splits_hold_out_their_targets(synthetic_ocid_root):
    for version, field in (("novel-instances", "target"), ("novel-classes", "class")):
        train = json.loads((synthetic_ocid_root / "refer" / version / "train_expressions.json").read_text())["data"]
        test = json.loads((synthetic_ocid_root / "refer" / version / "test_expressions.json").read_text())["data"]
        assert train and test
        assert not {s[field] for s in train} & {s[field] for s in test}


def test_ground_truth_maps_decode_to_hits(synthetic_ocid_root):
    """The training maps of real samples decode back to grasps that score J@1 = 1 on them."""
    from groundgrasp.grasp import render_grasp_maps

    ds = OCIDVLGDataset(synthetic_ocid_root, "multiple", "test", image_size=416)
    hits = []
    for i in range(min(len(ds), 20)):
        rects = ds.rectangles[i]
        grasps = decode_grasps(*render_grasp_maps(rects, 480, 640), top_n=1)
        hits.append(jacquard_hit([g.as_array() for g in grasps], rects))
    assert all(hits)


def test_maps_drawn_in_the_letterbox_frame_match_the_release_render_then_warp(synthetic_ocid_root):
    from groundgrasp.data.letterbox import letterbox_matrix
    from groundgrasp.data.ocid_vlg import letterbox_grasp_maps
    from groundgrasp.grasp import render_grasp_maps

    ds = OCIDVLGDataset(synthetic_ocid_root, "multiple", "test", image_size=416)
    fwd, _ = letterbox_matrix(480, 640, 416)
    for i in range(5):
        rects = ds.rectangles[i]
        ours = letterbox_grasp_maps(rects, 480, 640, 416)
        full = render_grasp_maps(rects, 480, 640)  # the release: draw at 640x480, warp linearly
        warped = np.stack([cv2.warpAffine(m, fwd, (416, 416), flags=cv2.INTER_LINEAR, borderValue=b)
                           for m, b in zip(full, (0, 0, 1, 0))])
        # equal up to resampling: thin fills rasterise a pixel apart at the two resolutions
        assert np.abs(ours[0] - warped[0]).max() < 0.25 and np.abs(ours[0] - warped[0]).mean() < 0.001  # quality
        assert np.abs(ours[3] - warped[3]).max() < 0.2 and np.abs(ours[3] - warped[3]).mean() < 0.001  # width
        inside = (np.abs(ours[1] - warped[1]) < 0.05) & (np.abs(ours[2] - warped[2]) < 0.05)
        assert inside.mean() > 0.995  # sin / cos differ only along rectangle edges


def _copy(root, tmp_path):
    dst = tmp_path / "ocid"
    shutil.copytree(root, dst)
    return dst


def _edit_first_sample(root, fn):
    """Edit sample 0 of a pristine copy of the test split (earlier edits are undone)."""
    f = root / "refer" / "multiple" / "test_expressions.json"
    pristine = f.with_suffix(".orig")
    if not pristine.exists():
        shutil.copy(f, pristine)
    data = json.loads(pristine.read_text())
    fn(data["data"][0])
    f.write_text(json.dumps(data))
    return data["data"][0]


def _files(root, sample):
    seq, img = sample["image_filename"].split(",")
    return {k: root / seq / k / img for k in ("rgb", "depth", "seg_mask_instances_combi")}


def test_bad_grasps_are_named(synthetic_ocid_root, tmp_path):
    root = _copy(synthetic_ocid_root, tmp_path)
    _edit_first_sample(root, lambda s: s.__setitem__("grasps", [s["grasps"][0][:3]]))
    with pytest.raises(DatasetError, match=r"test_expressions.json sample 0 .*grasp 0 has 3 corners"):
        OCIDVLGDataset(root, "multiple", "test")

    def zero_width(s):  # p4 = p1 and p3 = p2: width 0; plus one good grasp
        g = s["grasps"][0]
        s["grasps"] = [[g[0], g[1], g[1], g[0]], g]
    _edit_first_sample(root, zero_width)
    ds = OCIDVLGDataset(root, "multiple", "test")  # the degenerate grasp is dropped, and said so
    assert len(ds.rectangles[0]) == 1 and "sample 0" in ds.dropped_grasps[0]
    _edit_first_sample(root, lambda s: s.__setitem__("grasps", [[s["grasps"][0][0]] * 4]))
    with pytest.raises(DatasetError, match="sample 0 .*no grasp with non-zero width"):
        OCIDVLGDataset(root, "multiple", "test")


def test_bad_depth_and_masks_are_named(synthetic_ocid_root, tmp_path):
    root = _copy(synthetic_ocid_root, tmp_path)
    sample = json.loads((root / "refer" / "multiple" / "test_expressions.json").read_text())["data"][0]
    files = _files(root, sample)
    ds = OCIDVLGDataset(root, "multiple", "test")
    depth = cv2.imread(str(files["depth"]), cv2.IMREAD_UNCHANGED)

    cv2.imwrite(str(files["depth"]), np.zeros_like(depth))
    with pytest.raises(DatasetError, match="sample 0 .*all zero or NaN"):
        ds[0]
    cv2.imwrite(str(files["depth"]), cv2.resize(depth, (320, 240), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(DatasetError, match=r"sample 0 .*depth .* is \(320, 240\), its RGB .* is \(640, 480\)"):
        ds[0]
    files["depth"].unlink()
    with pytest.raises(DatasetError, match="depth image .* does not exist"):
        ds[0]
    # NaN pixels (float depth files): documented handling, they normalise to 0
    nan_depth = (depth.astype(np.float32) / 1000)
    nan_depth[200:240, 300:340] = np.nan
    from groundgrasp.data.ocid_vlg import normalise_depth

    out = normalise_depth(nan_depth, 416, "test")
    assert np.isfinite(out).all() and out[0, 52 + int(220 * 0.65), int(320 * 0.65)] == 0.0  # (220, 320) letterboxed
    cv2.imwrite(str(files["depth"]), depth)
    ids = cv2.imread(str(files["seg_mask_instances_combi"]), cv2.IMREAD_UNCHANGED)
    ids[ids == sample["answer"]] = 0
    cv2.imwrite(str(files["seg_mask_instances_combi"]), ids)
    with pytest.raises(DatasetError, match=f"sample 0 .*no pixel with the referred id {sample['answer']}"):
        ds[0]


def test_missing_dataset_says_how_to_get_it(tmp_path):
    with pytest.raises(DatasetError, match="OCID-VLG: missing .*test_expressions.json.*github.com/gtziafas/OCID-VLG"):
        OCIDVLGDataset(tmp_path / "nowhere", "multiple", "test")
    with pytest.raises(DatasetError, match="unknown OCID-VLG version"):
        OCIDVLGDataset(tmp_path, "several", "test")


def test_etrg_parameter_count_matches_the_release():
    import groundgrasp

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = groundgrasp.create_model("rgs", "r50", depth_weights=None)
    s = model.parameter_summary()
    assert s["adapter"] == 2_036_608 and s["depth"] == 11_201_600
    assert s["trainable"] == 44_412_357  # the release's own count (paper: 44.41M)
    x = torch.randn(1, 3, 416, 416)
    model.eval()
    with torch.no_grad():
        out = model(x, torch.randint(1, 400, (1, 20)), torch.rand(1, 1, 416, 416))
    assert out.logits.shape == (1, 1, 416, 416) and out.grasp.shape == (1, 4, 416, 416)
    with pytest.raises(ValueError, match="pass a .* depth map"):
        model(x, torch.randint(1, 400, (1, 20)))


def test_depth_off_removes_the_branch():
    import groundgrasp

    model = groundgrasp.create_model("rgs", "tiny", image_size=128, depth=False, dim=64, decoder_ffn_dim=64)
    s = model.parameter_summary()
    assert s["depth"] == 0 and model.backbone.adapter.depth_norm is None
    out = model(torch.randn(2, 3, 128, 128), torch.randint(1, 400, (2, 20)))
    assert out.grasp.shape == (2, 4, 128, 128)


def test_narrow_depth_encoder_keeps_the_grid_and_round_trips(tmp_path):
    """depth_width narrows the depth ResNet-18 (same stages, same 1/16 grid); 64 stays the
    release's torchvision ResNet-18 and takes its state dict; the width travels in the config."""
    import torchvision

    import groundgrasp
    from groundgrasp.factory import model_from_config
    from groundgrasp.models.etrg import DepthEncoder

    release, narrow = DepthEncoder(64, None), DepthEncoder(64, None, width=16)
    assert sum(p.numel() for p in release.parameters()) == 11_201_600
    n_narrow = sum(p.numel() for p in narrow.parameters())
    assert n_narrow < 11_201_600 / 12  # about (16/64)^2 of the weights
    depth = torch.rand(2, 1, 96, 64)
    assert release(depth).shape == narrow(depth).shape == (2, 6 * 4, 64)
    resnet = torchvision.models.resnet18(weights=None)
    torch.save(resnet.state_dict(), tmp_path / "r18.pth")
    loaded = DepthEncoder(64, str(tmp_path / "r18.pth"))
    assert loaded.pretrained and torch.equal(loaded.layer3[1].conv2.weight, resnet.layer3[1].conv2.weight)
    with pytest.raises(ValueError, match="depth_width=16: ImageNet ResNet-18 weights fit only width 64"):
        DepthEncoder(64, str(tmp_path / "r18.pth"), width=16)
    with pytest.raises(ValueError, match="task.model.depth_width must be a multiple of 8"):
        DepthEncoder(64, None, width=12)
    model = groundgrasp.create_model("rgs", "tiny", image_size=64, depth_weights=None, depth_width=16, dim=64, decoder_ffn_dim=64)
    assert model.parameter_summary()["depth"] == sum(p.numel() for p in model.depth_encoder.parameters())
    rebuilt = model_from_config(model.config)
    rebuilt.load_state_dict(model.state_dict())
    assert rebuilt.depth_encoder.layer1[0].conv1.out_channels == 16


def test_object_pixel_weights_scale_only_the_object_pixels():
    """mask_pos_weight / grasp_pos_weight multiply the loss of the object's (graspable) pixels only;
    1 is the release's loss, exactly."""
    import groundgrasp
    from groundgrasp.models.etrg import GraspSynthesisOutput

    g = torch.Generator().manual_seed(0)
    logits, grasp = torch.randn(2, 1, 8, 8, generator=g), torch.randn(2, 4, 8, 8, generator=g)
    mask = torch.zeros(2, 1, 8, 8)
    mask[:, :, 2:4, 2:4] = 1
    maps = torch.zeros(2, 4, 8, 8)
    maps[:, :, 2:4, 2:4] = 0.5  # quality 0.5 on the same pixels: the graspable region
    batch, out = {"mask": mask, "grasp_maps": maps}, GraspSynthesisOutput(logits, grasp, None)

    def terms(**weights):
        model = groundgrasp.create_model("rgs", "tiny", image_size=64, depth=False, dim=64, decoder_ffn_dim=64, **weights)
        return model.loss_terms(out, batch)

    release, weighted = terms(), terms(mask_pos_weight=5.0, grasp_pos_weight=3.0)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, mask, reduction="none")
    assert torch.allclose(release["bce"], bce.mean())
    assert torch.allclose(weighted["bce"], (bce * (1 + 4 * mask)).mean())
    l1 = torch.nn.functional.smooth_l1_loss(grasp, maps, reduction="none")
    for i, name in enumerate(("quality", "sin", "cos", "width")):
        assert torch.allclose(release[name], l1[:, i].mean())
        assert torch.allclose(weighted[name], (l1[:, i] * (1 + 2 * mask[:, 0])).mean())
    assert torch.equal(release["dice"], weighted["dice"])  # Dice is left as it is
    with pytest.raises(ValueError, match="task.model.mask_pos_weight must be > 0"):
        terms(mask_pos_weight=0.0)


@pytest.mark.parametrize("depth", ["true", "false"])
def test_rgs_trains_evaluates_and_saves_pictures(synthetic_ocid_root, tmp_path, depth):
    from groundgrasp import from_pretrained
    from groundgrasp.hub.artifact import CONFIG_NAME, export_checkpoint
    from groundgrasp.hub.loading import load_model
    from groundgrasp.inference import Predictor
    from groundgrasp.training.run import evaluate, train

    on_mask = depth == "false"  # one run of each decoding: the checkpoint records which
    cfg = compose(tiny_rgs_overrides(synthetic_ocid_root, tmp_path)
                  + [f"task.model.depth={depth}", f"task.metrics.grasps_on_predicted_mask={str(on_mask).lower()}"], output_dir=tmp_path / "run")
    metrics, objects = train(cfg)
    for k in ("val/J@1", "val/J@Any", "val/mIoU", "test/test/J@1", "test/val/J@Any"):
        assert k in metrics and 0.0 <= metrics[k] <= 1.0
    pics = sorted((objects["output_dir"] / "pictures").glob("*.png"))
    assert len(pics) == 2 and cv2.imread(str(pics[0])).shape[1] == 3 * 128
    ckpt = objects["output_dir"] / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    assert not any(k.startswith("model.backbone.clip.") for k in state)
    assert any(k.startswith("model.depth_encoder.") for k in state) == (depth == "true")
    ev = compose(tiny_rgs_overrides(synthetic_ocid_root, tmp_path) + [f"task.model.depth={depth}", f"ckpt_path={ckpt}"],
                 config_name="eval", output_dir=tmp_path / "eval")
    results, _ = evaluate(ev)
    assert set(results) == {"val", "test"} and "J@1" in results["test"]
    saved = json.loads((tmp_path / "eval" / "test_metrics.json").read_text())
    assert saved["splits"]["test"]["J@Any"] == pytest.approx(results["test"]["J@Any"])
    # predict ranks grasps as the run evaluated them, from the checkpoint and from its artifact
    recorded = {"grasps_on_predicted_mask": on_mask}
    loaded = load_model(ckpt)
    assert loaded.recorded_decoding == recorded and Predictor(loaded).grasps_on_predicted_mask == on_mask
    artifact = export_checkpoint(ckpt, tmp_path / "artifact")
    assert json.loads((artifact / CONFIG_NAME).read_text())["decoding"] == recorded
    assert ("times the predicted mask" in (artifact / "README.md").read_text()) == on_mask
    assert Predictor(from_pretrained(artifact)).grasps_on_predicted_mask == on_mask
