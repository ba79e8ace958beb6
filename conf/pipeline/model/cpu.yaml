# @package _global_
# model=cpu (the default): every stage at the CPU scale (the values of conf/pipeline.yaml), and the students' tiny
# backbone at patch 4: each 64x64 view reaches the language model as 64 tokens, not the cpu preset's 16. On the
# validation scenes of the main job's store it lifted both students' PushCube from 9/30 and 13/30 (patch 8, 1,500 steps)
# to 20/30 and 19/30 (patch 4, 1,000 steps), beside the reference's 16/30 (docs/results.md "The main job's students:
# patch 4"); it costs 2.5x a student step, paid by 1,000 steps instead of 1,500.
model:
  backbone:
    patch_size: 4
