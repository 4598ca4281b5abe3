"""The per-frame chain-of-thought: record, motion segmentation, template generator, rendering, VLM client.

``inputs`` reads the graph and frame tables into typed per-frame views (``CotInputs``); ``motion``
finds the grasps and the subtask plan from the episode's own motion; ``build`` makes an episode's
records; ``record`` is the structured record (schema ``schemas/cot_record.json``); ``template``
writes its language offline; ``render`` makes the tagged text; ``vlm`` talks to an OpenAI-compatible
server with a disk cache.
"""
