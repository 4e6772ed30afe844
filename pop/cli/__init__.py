"""The ``pop`` command: the model's commands (``pop.model.cli``) and the service's ``pop serve``
(``pop.service.cli``), one parser above the packages it drives."""
