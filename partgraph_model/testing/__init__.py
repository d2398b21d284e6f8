"""Test and benchmark support, not used at run time: a one-shape-at-a-time reference of
the batched losses (:mod:`.reference`), random box shapes and datasets
(:mod:`.synthetic`) and toy point-cloud datasets (:mod:`.toy_clouds`)."""
