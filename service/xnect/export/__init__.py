"""Animation files of tracked people: the motion on a rig (BVH, GLB, VRMA, FBX, a user's own
character).

``motion.py`` turns the tracker's per-frame people into one ``PersonMotion`` per id (the
floor's world frame, Y up, a T-pose rest); ``rigs.py`` names the bones for each preset
(xnect, mixamo, unity, vrm, rigify, ue5); the writers take those two and nothing else.
"""
