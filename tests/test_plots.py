import torch

from fvla_rl.plots import save_loss_png, save_recon_png


def test_recon_png_shows_each_clip_above_its_reconstruction(tmp_path):
    import cv2

    g = torch.Generator().manual_seed(0)
    clip = torch.randint(0, 256, (1, 5, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    recon = torch.randint(0, 256, clip.shape, dtype=torch.uint8, generator=g)
    save_recon_png(tmp_path / "r.png", [clip], [recon])
    img = cv2.cvtColor(cv2.imread(str(tmp_path / "r.png")), cv2.COLOR_BGR2RGB)
    # header 18 px, then 2 rows of (32 + 2 border) * 4 px; label margin 56 px, then 2 views x frames {1, 3, 5}
    assert img.shape == (18 + 2 * 136, 56 + 6 * 136, 3)
    tile = lambda row, col: torch.from_numpy(
        img[18 + row * 136 + 4 : 18 + row * 136 + 132, 56 + col * 136 + 4 : 56 + col * 136 + 132]
    )
    up = lambda x: x.permute(1, 2, 0).repeat_interleave(4, 0).repeat_interleave(4, 1)
    assert torch.equal(tile(0, 0), up(clip[0, 0, 0]))  # original, base view, frame 1
    assert torch.equal(tile(1, 5), up(recon[0, 4, 1]))  # reconstruction, wrist view, frame 5


def test_loss_png_is_written_and_an_empty_loss_writes_nothing(tmp_path):
    save_loss_png(tmp_path / "l.png", [1.0 / (i + 1) for i in range(50)])
    save_loss_png(tmp_path / "none.png", [])
    assert (tmp_path / "l.png").stat().st_size > 1000 and not (tmp_path / "none.png").exists()
