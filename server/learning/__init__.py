"""What every algorithm shares on the training side: the training process and its work
(``trainer``), the fair scheduler, and export. Each algorithm is a package of its own below it
(``dqn``)."""
