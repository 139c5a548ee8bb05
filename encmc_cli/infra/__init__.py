"""What every layer of encmc stands on, knowing nothing of motions or keys: outputs written atomically
(:mod:`~encmc_cli.infra.atomic`) or edited in place (:mod:`~encmc_cli.infra.inplace`), small key files read safely
(:mod:`~encmc_cli.infra.safefiles`), Ctrl-C and signals (:mod:`~encmc_cli.infra.interrupts`) and helper processes
(:mod:`~encmc_cli.infra.workers`). These modules import nothing of encmc but each other, :mod:`encmc_cli.errors`
and :mod:`encmc_cli.config` (tests/test_import_graph.py holds it)."""
