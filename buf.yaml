# buf's configuration for the gRPC contract (proto/, package hcg.v1). scripts/test.sh runs
# `buf lint` and `buf breaking --against releases/proto/v0.1.0` with the pinned buf that
# scripts/setup.sh installs into .deps/buf.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
  # No rule is excepted for the whole module. Three RPCs reuse a message on purpose, each with
  # its reason in a comment beside it in sim.proto and a `buf:lint:ignore` for exactly the
  # rules that reuse breaks: Reset returns StepResponse (the same batch, one decoder), and
  # StepStream takes and returns Step's messages (it is Step pipelined).
breaking:
  # FILE: the strictest set (generated code keeps compiling, not only the wire bytes), since
  # the Rust and Python sides both build from these files.
  use:
    - FILE
