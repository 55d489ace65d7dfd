"""Training the HCG hierarchy against a server (needs the train extra: torch), with a run's
config from ``hcg.config`` and its networks from ``hcg.models.networks``: ``batches`` (expert
steps in memory as training batches), ``offline`` training
(plan encoder + policy, BC, sampler, single-object policy), ``dagger`` (its rounds on the
server's expert), ``online`` training (critic and option classifier) with its ``replay``
buffer and ``runlog`` (metrics); their progress bars are ``hcg.progress``. No evaluation and
no command line here (``hcg.eval``, ``hcg.cli``)."""
