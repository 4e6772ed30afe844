"""The ``pop`` command: the model's commands (``model.cli``) and the service's ``pop serve``
(``service.cli``), one parser above the packages it drives."""
