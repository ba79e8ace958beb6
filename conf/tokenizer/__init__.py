"""The ``model`` options of stage `tokenizer` (``pkg://fvla_rl.conf.tokenizer``, on the search path of
``conf/tokenizer.yaml``)."""
