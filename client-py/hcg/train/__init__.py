"""Training the HCG hierarchy against a server (needs the train extra: torch): ``config`` (a
run's presets and files, ``TrainConfig.scene_options``), ``batches`` (expert steps in memory
as training batches), ``networks`` (every network of a run in one file), ``offline`` training
(plan encoder + policy, BC, sampler, single-object policy), ``dagger`` (its rounds on the
server's expert), ``online`` training (critic and option classifier) with its ``replay``
buffer, ``runlog`` (metrics) and ``progress`` (bars). No evaluation and no command line here
(``hcg.eval``, ``hcg.cli``)."""
