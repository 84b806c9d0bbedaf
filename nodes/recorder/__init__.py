"""The recorder process: every topic of a station run into a recording (MCAP, msgpack).
"""
