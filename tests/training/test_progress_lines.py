"""IterationProgressBar announces an iteration that follows a slow one, so a long step is never silent."""

from types import SimpleNamespace

import rlwg.training.callbacks as callbacks
from rlwg.training.callbacks import IterationProgressBar


def test_an_iteration_after_a_slow_one_is_announced_when_it_starts(monkeypatch, capsys):
    clock = [100.0]
    monkeypatch.setattr(callbacks.time, "monotonic", lambda: clock[0])
    bar = IterationProgressBar(every_n=0, every_s=None, slow_s=10.0)
    bar.train_progress_bar = SimpleNamespace(disable=True)  # no terminal: lines only
    trainer = SimpleNamespace(global_step=0, max_steps=5, callback_metrics={})
    durations = [3.0, 25.0, 4.0]  # iteration 2 follows a fast one, 3 a slow one, 4 a fast one
    for step, seconds in enumerate(durations):
        bar.on_train_batch_start(trainer, None, None, 0)
        clock[0] += seconds
        trainer.global_step = step + 1
        bar.on_train_batch_end(trainer, None, None, None, 0)
    bar.on_train_batch_start(trainer, None, None, 0)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert lines == ["[rlwg] iteration 3/5 started (the last took 25 s)"]
