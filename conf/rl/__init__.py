"""The ``model`` options of stage `rl` (``pkg://fvla_rl.conf.rl``, on the search path of ``conf/rl.yaml``)."""
