"""Stage ``train localizer``: the pixel-wise 3D localization network, fine-tuned on the store's own
geometric layer and kept in the store.
"""

from mapstore.perception.localizer import save, train


def run(store, epochs=20, seed=0, progress=None):
    """``mapstore train localizer``: train and store the weights as one version; returns the card."""
    net, card = train(store, epochs=epochs, seed=seed, progress=progress)
    blob, text = save(net, card)
    with store.stage("train-localizer", dict(epochs=epochs, seed=seed)) as w:
        w.remove_where("store_models", "name = ?", ("localizer",))
        w.add("store_models", [dict(name="localizer", weights=blob, card=text)])
        w.report = card
    return card
