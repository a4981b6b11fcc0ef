# The paper's TENSFormer at the shipped model's budget: the `shipped` preset (weights/cpu's sizes,
# its 1200 world-model steps) with every option not in the paper off (world.ego_priors: the
# warp and motion priors, the ordinal pose head, the guidance residual, tied embeddings, the exact
# keep), trained on the shipped tokenizer and the default synthetic world:
#   occtens synth --out synth --seed 0 && occtens index --source occ3d --root synth --out synth.json
#   occtens train world --preset shipped --config configs/paper_options_cpu.yaml --data synth.json \
#       --tokenizer weights/cpu --out RUN [--max-minutes M, then --resume]
# (about 90 minutes on two cores). Its figures are the README's "paper's options only" rows:
#   python scripts/measure_headline.py --data synth.json --out docs/results/headline/default --paper RUN
world:
  ego_priors: null
