"""Clients of the ARAS service: programs that call it over HTTP, such as the closed-loop simulator."""
