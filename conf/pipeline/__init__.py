"""The ``model`` options of stage `pipeline` (``pkg://fvla_rl.conf.pipeline``, on the search path of
``conf/pipeline.yaml``)."""
