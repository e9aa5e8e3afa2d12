"""Making weights: the data (training.data: synthetic pairs, builders, OANet-layout files),
the loss, training, fine-tuning on a map (adapt), export, and night renderings of day images.

    python -m mgnet_hloc.training.data.build    # training / validation files
    python -m mgnet_hloc.training.train         # weights from them
    python -m mgnet_hloc.training.export        # a training checkpoint -> shippable weights
    python -m mgnet_hloc.training.adapt         # fine-tune the weights on a map's own images

It imports the core (mgnet_hloc's network, matcher and I/O); the core never imports it, nor
does it import mgnet_hloc.evaluation (tests/test_code_structure.py).
"""
