"""Where the learners run, as the serving process sees them: local training processes
(``supervisor``), Ray actors (``cluster``), and brains shared by name across gateways
(``sharing``)."""
