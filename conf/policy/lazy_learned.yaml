# Beyond the paper (docs/beyond.md, "A learned similarity"): the paper's rule with situations
# matched in an embedding learned from the policy's own memory when it is set
# (lazyq_torch.lazy.learned.LearnedEmbedding: memory tensors only, seeded Adam). The matchers
# search phi(s) and the keys [phi(s), w a]; every matcher and backend works on them.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
situation_transform:
  _target_: lazyq_torch.lazy.learned.LearnedEmbedding
  embedding: linear
  objective: utility
  embedding_dim: null
  hidden_dim: 64
  train_steps: 200
  learning_rate: 0.01
  weight_decay: 0.0
  batch_size: 128
  max_train_entries: 4000
  discount: 0.5
  scale: input
  seed: 0
