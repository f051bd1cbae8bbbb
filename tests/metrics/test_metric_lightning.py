"""The metrics log straight from a LightningModule: ``self.log("val/dtri", self.dtri)``."""

import lightning as L
import pytest
import torch
from _references import random_pairs
from torch.utils.data import DataLoader, TensorDataset

from rlwg.metrics import DTRI, VideoQuality
from rlwg.metrics.functional import dtri


class Logs(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(1, 1)
        self.dtri = DTRI(per_pair=True)
        self.video = VideoQuality()

    def validation_step(self, batch, batch_idx):
        d_src, d_tgt, R, t, K, s_vis, s_mot = batch
        self.dtri.update(d_src, d_tgt, R, t, K, K)
        self.video.update(s_vis, s_mot)
        self.log("val/dtri", self.dtri)
        self.log("val/video", self.video)


@pytest.mark.filterwarnings("ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated")  # inside lightning
def test_logged_epoch_value_is_the_whole_set():
    d_src, d_tgt, R, t, K = random_pairs(10, seed=4)
    s_vis, s_mot = torch.rand(10), torch.rand(10)
    loader = DataLoader(TensorDataset(d_src, d_tgt, R, t, K, s_vis, s_mot), batch_size=3)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.validate(Logs(), loader, verbose=False)
    logged = trainer.callback_metrics
    torch.testing.assert_close(logged["val/dtri"], dtri(d_src, d_tgt, R, t, K, K, per_pair=True))
    torch.testing.assert_close(logged["val/video"], 0.5 * (s_vis + s_mot).mean())
