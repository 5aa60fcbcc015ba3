"""Parts shared by the algorithms and the front-ends of :mod:`sb3_causaldyna`."""
