# Training budget of `make demo` (rig train --preset cpu --config configs/train_demo.yaml): the cpu preset's
# networks and schedule, with each stage's time budget cut so that the whole demo (collection, training of
# VIRDO++ and of the w/o-c_t ablation, evaluation) stays within 20 minutes on a 2-core machine. Each stage
# still stops early when its validation loss stops improving; `rig train` says at the end which happened.
stage1:
  max_minutes: 3.0
stage2:
  max_minutes: 3.5
