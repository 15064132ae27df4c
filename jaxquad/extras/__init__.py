"""Models beside the multirotor: the planar single-track car (`ground`), momentum-theory sizing
(`sizing`), and brushless motors and batteries (`motor`)."""
