fn main() {} // placeholder until the exporter bench lands
