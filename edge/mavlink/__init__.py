"""MAVLink hints for the flight controller: obstacle sectors, leaf/wood grid, rules, link.

The maths (obstacle.py, leafgrid.py, rules.py) is pure numpy/bytes and imports no
pymavlink; link.py imports pymavlink inside its functions only, so importing this
package stays light. The sink that ties them together is edge.stages.mavlink_sink.
"""
