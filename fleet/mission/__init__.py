"""Missions: scenarios, maps (shipped MAPF files, the warehouse generator), the options that
select them, the robots' configurations, and a run's result and the rules that end it.
"""
