"""Sand (thesis section 3.3): the constitutive law and yield tests (``law``), rigid clusters
(``clusters``), their rigid-body motion (``rigid``) and the stage (``stage``)."""
