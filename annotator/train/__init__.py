"""A small GraphCoT-VLA-style model trained on shards (CPU, minutes).

``dataset`` streams shard row groups into normalised samples, ``tokenizer`` is byte level,
``model`` holds the graph encoder, image encoder, prefix-LM backbone with its CoT head and the
flow-matching action expert, ``loop`` trains (``annotate train``), ``policy`` runs hybrid inference.
torch is imported by these modules only.
"""
