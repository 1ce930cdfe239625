"""test_all.py — the project's tests (pytest). One section per concern; each asserts real behaviour.

Run: .venv/bin/python -m pytest -q -p no:dash test_all.py
"""
import numpy as np
import pytest

# ==== env ====
# ==== end env ====

# ==== encoders ====
import warnings  # noqa: E402


def _enc_setup():
    import torch
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return torch


_ENC_SHAPES = {"resnet18": (128, 128, 3), "resnet10": (128, 128, 3), "depth": (2, 128, 128, 1),
               "voxnet": (50, 50, 40), "voxnet-pretrained": (50, 50, 40), "pointnet": (50, 50, 40)}


def _enc_make(kind, **kw):
    import encoders
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return encoders.make_encoder(kind, allow_random=True, **kw)


def test_enc_shapes_every_encoder():
    torch = _enc_setup()
    import encoders
    for kind, tail in _ENC_SHAPES.items():
        for kw in ([{}, {"pooling": "spatial_learned_embeddings"}] if kind.startswith("resnet") else [{}]):
            enc = _enc_make(kind, **kw)
            hi = 2 if enc.obs_key == "voxel" else 256
            x = torch.randint(0, hi, (3, *tail), dtype=torch.uint8)
            y = enc(x)
            assert enc.obs_key == encoders.OBS_KEY[kind]
            assert y.shape == (3, enc.out_dim) and y.dtype == torch.float32 and torch.isfinite(y).all(), kind
            assert enc.out_dim == (256 if kind == "depth" else 128)
            assert y.abs().max() <= 1.0  # tanh bottleneck
            with pytest.raises(ValueError, match=kind):
                enc(torch.zeros(3, 7, 7, dtype=torch.uint8))
    with pytest.raises(ValueError, match="voxnet-pretrained"):
        encoders.make_encoder("vit")


def test_enc_depth_encoder_is_shared_across_cameras():
    torch = _enc_setup()
    enc = _enc_make("depth").eval()
    a = torch.randint(0, 256, (2, 1, 128, 128, 1), dtype=torch.uint8)
    b = torch.randint(0, 256, (2, 1, 128, 128, 1), dtype=torch.uint8)
    y = enc(torch.cat([a, b], 1))                      # one module, camera 0 then camera 1
    y_swapped = enc(torch.cat([b, a], 1))
    assert torch.allclose(y[:, :128], y_swapped[:, 128:], atol=1e-5)
    assert torch.allclose(y[:, 128:], y_swapped[:, :128], atol=1e-5)


def test_enc_random_shift_3d_moves_single_voxel_by_drawn_shift():
    torch = _enc_setup()
    import encoders
    b = 16
    x = torch.zeros(b, 50, 50, 40, dtype=torch.uint8)
    pos = torch.tensor([25, 20, 12]) + torch.arange(b)[:, None] % 3
    x[torch.arange(b), pos[:, 0], pos[:, 1], pos[:, 2]] = 1
    y, d = encoders.random_shift_3d(x, pad=3, generator=torch.Generator().manual_seed(1), return_shift=True)
    assert d.shape == (b, 3) and d.abs().max() <= 3 and len(set(map(tuple, d.tolist()))) > 1  # per-sample shifts
    assert y.dtype == torch.uint8 and y.shape == x.shape and int(y.sum()) == b
    got = y.flatten(1).argmax(1)
    want = pos + d
    assert torch.equal(got, want[:, 0] * 2000 + want[:, 1] * 40 + want[:, 2])
    # same generator seed -> same shift; a voxel at the border shifted outward disappears (zero padding)
    y2 = encoders.random_shift_3d(x, pad=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(y, y2)
    e = torch.zeros(64, 50, 50, 40, dtype=torch.uint8)
    e[:, 0, 0, 0] = 1
    ye, de = encoders.random_shift_3d(e, generator=torch.Generator().manual_seed(2), return_shift=True)
    assert torch.equal(ye.flatten(1).sum(1) == 1, (de >= 0).all(1))


def test_enc_random_shift_2d_moves_pixel_and_replicates_edges():
    torch = _enc_setup()
    import encoders
    for lead in ((8,), (8, 2)):
        x = torch.zeros(*lead, 32, 32, 3, dtype=torch.uint8)
        x[..., 16, 10, :] = 255
        y, d = encoders.random_shift_2d(x, pad=4, generator=torch.Generator().manual_seed(3), return_shift=True)
        assert d.shape == (*lead, 2) and d.abs().max() <= 4 and y.shape == x.shape
        flat_y, flat_d = y.reshape(-1, 32, 32, 3), d.reshape(-1, 2)
        assert len(set(map(tuple, flat_d.tolist()))) > 1
        for yi, di in zip(flat_y, flat_d):
            assert yi[16 + di[0], 10 + di[1]].tolist() == [255] * 3 and int(yi.sum()) == 3 * 255
    # replicate padding: a vertical ramp shifted down by dy repeats its first row dy times
    ramp = torch.arange(32, dtype=torch.float32).view(1, 32, 1, 1).expand(16, 32, 32, 1)
    y, d = encoders.random_shift_2d(ramp, pad=4, generator=torch.Generator().manual_seed(4), return_shift=True)
    for yi, (dy, dx) in zip(y, d.tolist()):
        assert torch.equal(yi[:, 0, 0], (torch.arange(32) - dy).clamp(0, 31).float())


def test_enc_frozen_parts_get_no_grad_and_stay_fixed():
    torch = _enc_setup()
    for kind, frozen_names in (("resnet18", ["trunk"]), ("voxnet-pretrained", ["conv1", "ln0", "conv2"])):
        enc = _enc_make(kind).train()
        frozen = {n: p.detach().clone() for n, p in enc.named_parameters() if n.split(".")[0] in frozen_names}
        buffers = {n: b.clone() for n, b in enc.named_buffers() if "running" in n}
        trainable = {n: p.detach().clone() for n, p in enc.named_parameters() if p.requires_grad}
        assert frozen and trainable and not any(p.requires_grad for n, p in enc.named_parameters() if n in frozen)
        assert all(not getattr(enc, n).training for n in frozen_names) and enc.training
        opt = torch.optim.Adam([p for p in enc.parameters() if p.requires_grad], lr=1e-2)
        tail = _ENC_SHAPES[kind]
        x = torch.randint(0, 2 if kind.startswith("vox") else 256, (4, *tail), dtype=torch.uint8)
        enc(x).square().mean().backward()
        assert all(p.grad is None for n, p in enc.named_parameters() if n in frozen)
        opt.step()
        params = dict(enc.named_parameters())
        assert all(torch.equal(params[n], v) for n, v in frozen.items())
        assert all(torch.equal(b, dict(enc.named_buffers())[n]) for n, b in buffers.items())  # BN stats untouched
        assert any(not torch.equal(params[n], v) for n, v in trainable.items())


def _tv_resnet18_state_dict(torch):
    """A state_dict in torchvision's resnet18 key layout (as in resnet18-f37072fd.pth), made up here."""
    import encoders
    g = torch.Generator().manual_seed(5)
    sd = {k: torch.randn(v.shape, generator=g) if v.is_floating_point() else v.clone()
          for k, v in encoders.ResNetTrunk().state_dict().items()}
    sd = {k: (v.abs() + 0.5 if k.endswith("running_var") else v) for k, v in sd.items()}
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    assert "layer2.0.downsample.0.weight" in sd and "bn1.num_batches_tracked" in sd
    return sd


def test_enc_torchvision_resnet18_weights_load(tmp_path, monkeypatch):
    torch = _enc_setup()
    import encoders
    sd = _tv_resnet18_state_dict(torch)
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(sd, path)
    enc = encoders.make_encoder("resnet18", pretrained=str(path))
    got = enc.trunk.state_dict()
    assert all(torch.equal(got[k], sd[k]) for k in got) and len(got) == len(sd) - 2
    # from torch hub's cache when no path is given
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "hub_home"))
    (tmp_path / "hub_home" / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(sd, tmp_path / "hub_home" / "hub" / "checkpoints" / "resnet18-f37072fd.pth")
    enc = encoders.make_encoder("resnet18")
    assert torch.equal(enc.trunk.layer4[1].conv2.weight, sd["layer4.1.conv2.weight"])
    # a wrong file says which keys
    del sd["layer3.0.conv1.weight"]
    torch.save(sd, path)
    with pytest.raises(ValueError, match="layer3.0.conv1.weight"):
        encoders.make_encoder("resnet18", pretrained=str(path))


def test_enc_missing_weights_give_clear_error(tmp_path, monkeypatch):
    _enc_setup()
    import encoders
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(encoders, "WEIGHTS_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="resnet18-f37072fd.pth"):
        encoders.make_encoder("resnet18")
    with pytest.raises(FileNotFoundError, match="resnet10.pt"):
        encoders.make_encoder("resnet10")
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "nope.npz"))
    monkeypatch.setattr(encoders, "VOXNET_SIM_WEIGHTS", str(tmp_path / "none.pt"))
    with pytest.raises(FileNotFoundError, match="pretrain-voxnet"):
        encoders.make_encoder("voxnet-pretrained")
    encoders._WARNED.clear()
    with pytest.warns(UserWarning, match="RANDOM"):
        encoders.make_encoder("resnet18", allow_random=True)


def test_enc_voxnet_npz_and_pt_weights_load(tmp_path):
    torch = _enc_setup()
    import encoders
    rng = np.random.default_rng(0)
    z = {"voxnet/conv1/conv3d/kernel:0": rng.normal(size=(5, 5, 5, 1, 64)), "voxnet/conv1/conv3d/bias:0": rng.normal(size=64),
         "voxnet/conv2/conv3d/kernel:0": rng.normal(size=(3, 3, 3, 64, 64)), "voxnet/conv2/conv3d/bias:0": rng.normal(size=64),
         "voxnet/conv3/conv3d/kernel:0": rng.normal(size=(2, 2, 2, 64, 128)), "voxnet/conv3/conv3d/bias:0": rng.normal(size=128)}
    for i in (1, 2, 3):
        for k in ("beta", "gamma", "moving_mean", "moving_variance"):
            z[f"voxnet/conv{i}/batch_normalization/{k}:0"] = rng.normal(size=64 if i < 3 else 128)
    z = {k: v.astype(np.float32) for k, v in z.items()}
    np.savez(tmp_path / "c-11.npz", **z)
    enc = encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "c-11.npz"))
    k1 = z["voxnet/conv1/conv3d/kernel:0"]
    assert np.allclose(enc.conv1.weight[7, 0, 1, 2, 3].item(), k1[1, 2, 3, 0, 7])       # DHWIO -> OIDHW
    assert np.allclose(enc.conv2.weight[5, 9, 0, 1, 2].item(), z["voxnet/conv2/conv3d/kernel:0"][0, 1, 2, 9, 5])
    assert enc.conv3.weight.shape == (32, 64, 2, 2, 2)                                  # first 32 of 128
    assert np.allclose(enc.conv3.weight[31, 63, 1, 0, 1].item(), z["voxnet/conv3/conv3d/kernel:0"][1, 0, 1, 63, 31])
    assert np.allclose(enc.conv3.bias.detach().numpy(), z["voxnet/conv3/conv3d/bias:0"][:32])
    assert np.allclose(enc.ln0.bias.detach().numpy(), z["voxnet/conv1/batch_normalization/beta:0"])
    assert np.allclose(enc.ln1.weight.detach().numpy(), z["voxnet/conv2/batch_normalization/gamma:0"])
    # our .pt round trip (trunk layers; the Dense head starts fresh unless load_head)
    enc.save_pt(str(tmp_path / "v.pt"), meta={"note": "test"})
    enc2 = encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "v.pt"))
    sd1, sd2 = enc.state_dict(), enc2.state_dict()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1 if not k.startswith("head."))
    assert not torch.equal(sd1["head.0.weight"], sd2["head.0.weight"])
    bad = dict(z)
    del bad["voxnet/conv2/conv3d/bias:0"]
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="voxnet/conv2/conv3d/bias:0"):
        encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "bad.npz"))


def test_enc_pointnet_points_deterministic_and_empty_grid():
    torch = _enc_setup()
    enc = _enc_make("pointnet", max_points=64).eval()
    x = torch.zeros(3, 50, 50, 40, dtype=torch.uint8)
    x[1, 10, 10, 10] = 1
    x[2, :, :, 30] = 1                                # 2500 occupied > 64: capped
    pts, valid = enc.points(x)
    assert pts.shape == (3, 64, 3) and valid.sum(1).tolist() == [0, 1, 64]
    assert torch.equal(pts[2], enc.points(x)[0][2])  # deterministic choice
    assert (pts[valid].abs() <= 1).all()
    y = enc(x)
    assert torch.isfinite(y).all() and not torch.allclose(y[0], y[1]) and not torch.allclose(y[1], y[2])


def _write_off(path, verts, faces):
    with open(path, "w") as f:
        f.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
        f.writelines(f"{v[0]:.4f} {v[1]:.4f} {v[2]:.4f}\n" for v in verts)
        f.writelines(f"3 {a} {b} {c}\n" for a, b, c in faces)


def test_enc_modelnet_pretraining_runs_and_loss_falls(tmp_path):
    torch = _enc_setup()
    import encoders
    from scipy.spatial.transform import Rotation
    cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    cube_f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
              (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet_f = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    for cls, (v, f) in {"cube": (cube_v, cube_f), "tetrahedron": (tet_v, tet_f)}.items():
        (tmp_path / cls / "train").mkdir(parents=True)
        for i in range(6):
            rot = Rotation.from_euler("z", 15 * i, degrees=True).as_matrix()
            _write_off(tmp_path / cls / "train" / f"{cls}_{i}.off", (v * (1 + 0.2 * i)) @ rot.T, f)
    grids, labels, classes = encoders.load_modelnet_folder(str(tmp_path), progress=False)
    assert grids.shape == (12, 50, 50, 40) and classes == ["cube", "tetrahedron"] and labels.tolist() == [0] * 6 + [1] * 6
    assert (grids.reshape(12, -1).sum(1) > 100).all()
    enc, hist = encoders.train_voxnet_classifier(grids, labels, classes, widths=(8, 8, 4), epochs=6, batch=6,
                                                 lr=3e-3, val_frac=0.0, seed=0, progress=False)
    assert hist["loss"][-1] < 0.7 * hist["loss"][0], hist["loss"]
    assert isinstance(enc, encoders.VoxNet) and enc.widths == (8, 8, 4)
# ==== end encoders ====

# ==== agents ====
# ==== end agents ====

# ==== baselines ====
# ==== end baselines ====

# ==== real ====
# ==== end real ====
