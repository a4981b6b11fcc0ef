# The CPU preset at length: the settings of the best two-core reconstruction runs (README, "What the demo does").
#   occtens train tokenizer --preset cpu --config configs/cpu_long.yaml --data DATA/index.json --out RUN
# Against the 15-minute demo it adds the paper's six scales, a 512-wide 1x1 hidden layer before the
# decoder's last conv and the hardest-voxel Lovasz subset, and trains 15000 steps (about two and a
# half hours on two cores; the cosine schedule is stretched over max_steps, so pick the length up front).
tokenizer:
  scales: [1, 5, 10, 15, 20, 25]
  out_hidden: 512
tokenizer_recipe:
  loss:
    lovasz_select: hardest
tokenizer_train:
  max_steps: 15000
  max_minutes: 155
