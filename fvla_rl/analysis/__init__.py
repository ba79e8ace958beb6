"""The paper's analyses as one-command experiments (``fvla analyze ...``, docs/analyses.md).

Each analysis is a pure tensor module (no Ray, Hydra or ManiSkill) and a command that loads model
directories and a store, computes it on held-out windows and writes ``<name>.json`` + ``<name>.png``:

    paac.py        Physics-Aware Action Consistency (appendix, Alg. ``alg:paac``) and the neighbour
                   consistency of latent embeddings behind Fig. 8
    paac_cli.py    ``fvla analyze paac MODEL_DIR [MODEL_DIR ...]``
    robustness.py  pixel perturbations (colour jitter, Gaussian noise) and the embedding / action drift metrics of
                   Table 14 (appendix "Robustness against Visually-Dominated Entanglement")
    robustness_cli.py  ``fvla analyze robustness MODEL_DIR [MODEL_DIR ...]``
    loading.py     what the commands share: model directories, their run's held-out split, window grids, the
                   teacher's tokenizer and latent cache, labels
    ablation.py    ``fvla ablation-table SWEEP_DIR [SWEEP_DIR ...]``: an ablation table (Tab. 5, 11, 13, Fig. 4/5) from
                   pipeline sweeps over variants x training seeds (reads trial summaries, trains nothing)

Imports point one way: this package sits above the stages (it reads their config defaults) and uses everything
below them; only ``fvla_rl.cli`` imports it (docs/architecture.md).
"""
