import torch

from rlwg.data.synthetic import SyntheticDataModule


def _indices(loader, n):
    out = []
    for batch in loader:
        out.append(batch["index"].tolist())
        if len(out) == n:
            break
    return out


def test_train_loader_resumes_at_the_saved_position(monkeypatch):
    # the order and the position matter here, not the pixels: skip rendering
    from rlwg.data.synthetic import dataset as ds

    monkeypatch.setattr(
        ds.SyntheticSequenceDataset, "__getitem__", lambda self, i: {"index": torch.tensor(i)}
    )
    dm = SyntheticDataModule(num_train=7, batch_size=2, shuffle_seed=3)
    loader = dm.train_dataloader()
    uninterrupted = []
    for _ in range(2):  # two epochs of 4 batches (7 = 2 + 2 + 2 + 1)
        uninterrupted += [b["index"].tolist() for b in loader]
    assert len(uninterrupted) == 8
    assert sorted(sum(uninterrupted[:4], [])) == list(range(7))
    assert uninterrupted[:4] != uninterrupted[4:]  # each epoch draws its own order

    first = dm.train_dataloader()
    seen = _indices(first, 3)
    state = first.state_dict()
    resumed = dm.train_dataloader()
    resumed.load_state_dict(state)
    rest = [b["index"].tolist() for b in resumed]
    assert seen + rest == uninterrupted[:4]
