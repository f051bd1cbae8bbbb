"""Data: the synthetic navigation world (``rlwg.data.synthetic``), counterfactual actions
(``rlwg.data.counterfactual``) and the on-disk sequence format for real datasets (``rlwg.data.sequences``)."""
