"""Studies built on the engine: dotted parameter ``paths``, input ``validate``-ion, the sweep ``spec``, its
``runner`` and result ``store``, the ``stats`` of a study, gradient ``tune``-ing, the paper's study (``paper``), single runs
(``single``) and the benchmark (``bench``)."""
