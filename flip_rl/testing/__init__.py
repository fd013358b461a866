"""testing: helpers for tests, benchmarks and examples; not part of the training path.

Small synthetic data the project generates itself (no LIBERO, no downloads) and untrained real modules, so
tests and benchmarks exercise the real code without real data or checkpoints. One module per idea:

- :mod:`flip_rl.testing.samples`: ``make_synthetic_sample``, a batch in the model-sample layout (moving
  squares with their exact flows, per-task language embeddings), no store needed;
- :mod:`flip_rl.testing.stores`: ``write_synthetic_store`` (an on-disk ``ClipStore`` of such episodes, hashed
  language) and ``synthetic_episode`` (one episode's schema rows);
- :mod:`flip_rl.testing.toy_episodes`: ``make_toy_store``, an in-memory episode store of visibly distinct toy
  tasks with successful and failed episodes (the value module's tests);
- :mod:`flip_rl.testing.world_models`: ``random_world_model``, real action / dynamics / value modules of a
  config's sizes, randomly initialised, bundled for planning;
- :mod:`flip_rl.testing.agents`: ``random_agent`` / ``random_dp_agent``, an untrained acting agent (a planning
  variant with the beam search over a random world model);
- :mod:`flip_rl.testing.benchmark_args`: the ``--store`` / ``--run-dir`` checks of the training benchmarks.

The library never imports this package (an import-linter contract in ``pyproject.toml`` checks it); it may
import any layer of the library.
"""
