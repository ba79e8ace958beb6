"""The ``model`` options of stage `collect` (``pkg://fvla_rl.conf.collect``, on the search path of
``conf/collect.yaml``)."""
