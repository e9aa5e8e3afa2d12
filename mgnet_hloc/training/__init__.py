"""Making weights: the data (training.data: synthetic pairs, builders, OANet-layout files),
the loss, training, fine-tuning on a map (adapt), export, and night renderings of day images.

    python -m mgnet_hloc.training.data.build    # training / validation files
    python -m mgnet_hloc.training.train         # weights from them
    python -m mgnet_hloc.training.export        # a training checkpoint -> shippable weights
    python -m mgnet_hloc.training.adapt         # fine-tune the weights on a map's own images

It imports mgnet_hloc's own modules (the network, matcher, features and files); the plugin's
core never imports it, and it never imports mgnet_hloc.evaluation
(tests/test_code_structure.py).
"""
