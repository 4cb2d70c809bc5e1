"""stalkbot detection library: point clouds, the front end, the three pipelines, evaluation, twin.

Pure library code: functions over a few small typed objects (a cloud, a stalk, a grasp point).
Nothing in here talks to the web or to hardware, and nothing keeps global state.
"""
