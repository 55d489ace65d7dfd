"""HCG past one machine, on Ray Core (the ``ray`` extra).

Every node runs one ``hcg-server serve`` on its own loopback and joins the Ray cluster with
``hcg_slot`` resources and its server's port as the node label ``hcg-port``
(``python -m hcg node start``, ``hcg.distributed.node``). Actors that need envs ask for one
``hcg_slot``, open their gRPC channel inside the actor to their node's server, and return whole
episodes in chunks; the driver writes datasets and tables and keeps the learner
(``hcg.distributed.cluster``: the actors and the work loop that survives lost nodes).

- ``collect``: ``python -m hcg collect --ray ADDRESS ...``, the same dataset as a local collect;
- ``evaluate``: ``python -m hcg eval --ray ADDRESS ...``, the same tables as a local evaluation;
- ``online``: online training with acting actors and the learner on the driver.

Nothing on the env client's path (``hcg``, ``hcg.make_vec``) imports this package or ray."""
