"""The ``model`` options of stages `pretrain` and `align` (``pkg://fvla_rl.conf.pretrain_align``, on the search path of
``conf/pretrain.yaml`` and ``conf/align.yaml``): one paper training protocol for both."""
