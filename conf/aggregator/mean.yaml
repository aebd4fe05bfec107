# Reduction of the utilities of a similar set; min is the paper's Pessimistic Algorithm.
_target_: lazyq_torch.aggregators.Aggregator
reduction: mean
