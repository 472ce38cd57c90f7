"""Example campaign specs, installed as package data: ``gimbal-mc examples --copy DIR``
writes them out; the web form offers them."""
