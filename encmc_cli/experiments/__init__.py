"""Experiments run on the public API: the paper's section 4 end to end (:mod:`~encmc_cli.experiments.demo`,
``encmc demo``) and the sensitivity studies of the loop (:mod:`~encmc_cli.experiments.studies`, ``encmc study``).
Nothing below the API imports them."""
