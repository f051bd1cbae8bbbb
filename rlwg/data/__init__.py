"""Data: the synthetic navigation world (``rlwg.data.synthetic``), counterfactual actions
(``rlwg.data.counterfactual``), the on-disk sequence format for real datasets (``rlwg.data.sequences``),
its converters (``rlwg.data.convert``) and its data module (:class:`SequenceDataModule`)."""

__all__ = ["SequenceDataModule"]


def __getattr__(name: str):
    # lazy (PEP 562): the converters and the sequence reader need no Lightning import
    if name == "SequenceDataModule":
        from rlwg.data.sequences_datamodule import SequenceDataModule

        return SequenceDataModule
    raise AttributeError(f"module 'rlwg.data' has no attribute {name!r}")
