# The standard "unseen-worlds" val set: 12 val scenes from the seed branch that no training
# set of any seed draws from, at the default val scenes' length and look.
#   occtens synth --unseen --val-scenes 12 --out UNSEEN
#   occtens index --source occ3d --root UNSEEN --out unseen.json
#   occtens eval forecast --data unseen.json --predictor RUN_OR_BASELINE --out REPORT.json
# Scene i is SeedSequence([seed, 3, i]) of the generator's seed tree (synth-s0-unseen-000 ...
# synth-s0-unseen-011); `occtens synth` training scenes are [seed, 1, i] and its ordinary val scenes
# [seed, 2, i] for every --seed, so no training set ever holds one of these worlds
# (occtens/data/synthetic/generate.py: SPLITS; tests/synthetic/test_synth_unseen.py checks it).
# The fields are occtens.data.synthetic.SynthConfig's; the ones not listed keep their defaults.
name: unseen-worlds
command: occtens synth --unseen --val-scenes 12
synth:
  unseen: true
  train_scenes: 0
  val_scenes: 12
  frames: 40
  seed: 0
  style: lidar
