"""The ``quaketag`` command line (:mod:`cli.main`): the pipeline's commands and the service's."""
